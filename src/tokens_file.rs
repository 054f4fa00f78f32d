//! The tokens file a server keeps for itself (`--auto-tokens-file`): a
//! server that must have tokens and is given none reads them from this
//! file, and its first start makes the file with one new admin token, as
//! a container's first start does. Several servers starting at once on
//! one file agree on one token: the file appears whole or not at all.

use std::io::Write;
use std::path::Path;

use crate::config::Role;

/// Random bytes in a made token (48 hex digits).
const TOKEN_BYTES: usize = 24;

/// The tokens read from the file, and the token made when this start made
/// the file.
#[derive(Debug)]
pub struct Loaded {
    pub tokens: Vec<(Role, String)>,
    /// The new admin token, when this call made the file.
    pub made: Option<String>,
}

/// Reads the tokens in `path`, making the file first (mode 0600, one
/// admin token) when there is none.
///
/// # Errors
///
/// The file cannot be read or written, has a line that is not `ROLE
/// TOKEN`, or has no token at all; the message names the file.
pub fn load_or_make(path: &Path) -> Result<Loaded, TokensFileError> {
    let io = |at: &Path| {
        let at = at.display().to_string();
        move |source| TokensFileError::Io { path: at, source }
    };
    match std::fs::read_to_string(path) {
        Ok(text) => return read(&text, path).map(|tokens| Loaded { tokens, made: None }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(io(path)(e)),
    }
    let token = new_token().map_err(|e| TokensFileError::Random(path.display().to_string(), e.to_string()))?;
    let text = format!(
        "# API tokens, one `ROLE TOKEN` a line (roles: viewer, operator, admin).\n\
         # formation-server made this file on its first start; edit it and restart to change them.\n\
         admin {token}\n"
    );
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    // Written whole beside it, then linked into place: `hard_link` fails
    // when the name exists, so a server that loses the race reads the
    // winner's complete file instead of a half-written one.
    static ATTEMPTS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let partial = path.with_file_name(format!(
        ".{}.{}-{}.partial",
        path.file_name().map_or("tokens".into(), |n| n.to_string_lossy()),
        std::process::id(),
        ATTEMPTS.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    let write = || -> std::io::Result<()> {
        let mut f = private_file(&partial)?;
        f.write_all(text.as_bytes())?;
        f.sync_all()
    };
    let linked = write().and_then(|()| std::fs::hard_link(&partial, path));
    let _ = std::fs::remove_file(&partial);
    match linked {
        Ok(()) => Ok(Loaded { tokens: vec![(Role::Admin, token.clone())], made: Some(token) }),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            let text = std::fs::read_to_string(path).map_err(io(path))?;
            read(&text, path).map(|tokens| Loaded { tokens, made: None })
        }
        Err(e) => Err(io(path)(e)),
    }
}

/// Why the tokens file could not be read or made; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum TokensFileError {
    /// It, or its folder, could not be read or written.
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    /// No random bytes for a token.
    #[error("making a token for {0}: {1}")]
    Random(String, String),
    /// A line that is not `ROLE TOKEN`.
    #[error("{0}")]
    Line(String),
    /// No token in it.
    #[error("{0} has no tokens; add a `ROLE TOKEN` line or delete it to have one made")]
    Empty(String),
}

fn read(text: &str, path: &Path) -> Result<Vec<(Role, String)>, TokensFileError> {
    let tokens = crate::config::Auth::parse_lines(text, &path.display().to_string()).map_err(TokensFileError::Line)?;
    if tokens.is_empty() {
        return Err(TokensFileError::Empty(path.display().to_string()));
    }
    Ok(tokens)
}

fn new_token() -> Result<String, getrandom::Error> {
    let mut bytes = [0u8; TOKEN_BYTES];
    getrandom::fill(&mut bytes)?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(unix)]
fn private_file(path: &Path) -> std::io::Result<std::fs::File> {
    use std::os::unix::fs::OpenOptionsExt;
    std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(path)
}

#[cfg(not(unix))]
fn private_file(path: &Path) -> std::io::Result<std::fs::File> {
    std::fs::OpenOptions::new().write(true).create_new(true).open(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("formation-tokens-file-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn the_first_call_makes_one_private_admin_token_and_later_calls_read_it() {
        let d = dir("first");
        let path = d.join("sub").join("tokens");
        let first = load_or_make(&path).unwrap();
        let token = first.made.clone().expect("the first call makes the file");
        assert_eq!(token.len(), 2 * TOKEN_BYTES);
        assert!(token.bytes().all(|b| b.is_ascii_hexdigit()));
        assert_eq!(first.tokens, vec![(Role::Admin, token.clone())]);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
        }
        let again = load_or_make(&path).unwrap();
        assert_eq!((again.made, again.tokens), (None, vec![(Role::Admin, token)]));
        // Nothing is left beside it.
        assert_eq!(std::fs::read_dir(d.join("sub")).unwrap().count(), 1);
        let other = load_or_make(&d.join("other")).unwrap().made.unwrap();
        assert_ne!(other, first.made.unwrap(), "each file gets its own token");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn servers_starting_together_agree_on_one_token() {
        let d = dir("race");
        let path = d.join("tokens");
        let loaded: Vec<Loaded> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..8).map(|_| s.spawn(|| load_or_make(&path).unwrap())).collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert_eq!(loaded.iter().filter(|l| l.made.is_some()).count(), 1, "{loaded:?}");
        assert!(loaded.windows(2).all(|w| w[0].tokens == w[1].tokens));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_file_that_is_not_tokens_is_refused_naming_it() {
        let d = dir("bad");
        std::fs::create_dir_all(&d).unwrap();
        let path = d.join("tokens");
        std::fs::write(&path, "# nothing here\n").unwrap();
        let e = load_or_make(&path).unwrap_err().to_string();
        assert!(e.contains("tokens") && e.contains("has no tokens"), "{e}");
        std::fs::write(&path, "root 0123456789abcdef\n").unwrap();
        let e = load_or_make(&path).unwrap_err().to_string();
        assert!(e.contains(":1:") && e.contains("no role"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }
}
