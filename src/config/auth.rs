//! The API tokens and the roles they give.

use std::net::SocketAddr;

use super::{bad, ConfigError, ServeArgs};

/// What a token lets its holder do; each role may do what the ones before
/// it may.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// Read and stream: every `GET`, our WebSocket and Foxglove's without
    /// commands.
    Viewer,
    /// Also command sessions: the leader, obstacles, pause, settings,
    /// advance; commands over both WebSockets.
    Operator,
    /// Also create and delete sessions and delete recordings.
    Admin,
}

impl std::str::FromStr for Role {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "viewer" => Ok(Role::Viewer),
            "operator" => Ok(Role::Operator),
            "admin" => Ok(Role::Admin),
            _ => Err(format!("no role {s:?}: the roles are viewer, operator and admin")),
        }
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Role::Viewer => "viewer",
            Role::Operator => "operator",
            Role::Admin => "admin",
        })
    }
}

/// Tokens shorter than this are refused: a token is a secret to guess.
pub const MIN_TOKEN_CHARS: usize = 16;

/// The API tokens. With none, the server is open to whoever reaches it,
/// which it allows only on a loopback address unless told
/// `insecure_no_auth`. Its `Debug` never shows a token.
#[derive(Clone, Default, PartialEq)]
pub struct Auth {
    tokens: Vec<(Role, String)>,
    pub insecure_no_auth: bool,
}

impl std::fmt::Debug for Auth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let roles: Vec<Role> = self.tokens.iter().map(|t| t.0).collect();
        f.debug_struct("Auth").field("tokens", &roles).field("insecure_no_auth", &self.insecure_no_auth).finish()
    }
}

impl Auth {
    /// Tokens and their roles; each token at least [`MIN_TOKEN_CHARS`]
    /// long and given once.
    pub fn new(tokens: Vec<(Role, String)>) -> Result<Self, String> {
        for (i, (_, t)) in tokens.iter().enumerate() {
            if t.chars().count() < MIN_TOKEN_CHARS {
                return Err(format!("token {} is shorter than {MIN_TOKEN_CHARS} characters", i + 1));
            }
            if t.chars().any(|c| c.is_whitespace() || c.is_control()) {
                return Err(format!("token {} has a space or a control character", i + 1));
            }
            if tokens[..i].iter().any(|(_, u)| u == t) {
                return Err(format!("token {} is given twice", i + 1));
            }
        }
        Ok(Auth { tokens, insecure_no_auth: false })
    }

    /// Whether every request is let in (no tokens).
    pub fn open(&self) -> bool {
        self.tokens.is_empty()
    }

    /// The role of a token, comparing in constant time per token.
    pub fn role(&self, token: &str) -> Option<Role> {
        let mut found = None;
        for (role, t) in &self.tokens {
            if constant_time_eq(t.as_bytes(), token.as_bytes()) {
                found = Some(*role);
            }
        }
        found
    }

    /// `ROLE TOKEN` lines (`#` comments, blank lines), or the same
    /// comma-separated as `ROLE:TOKEN` (the environment's form).
    pub fn parse_lines(text: &str, source: &str) -> Result<Vec<(Role, String)>, String> {
        let mut out = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let (role, token) =
                line.split_once(char::is_whitespace).ok_or_else(|| format!("{source}:{}: want `ROLE TOKEN`", n + 1))?;
            out.push((role.parse().map_err(|e| format!("{source}:{}: {e}", n + 1))?, token.trim().to_string()));
        }
        Ok(out)
    }

    pub fn parse_list(list: &str) -> Result<Vec<(Role, String)>, String> {
        list.split(',')
            .map(str::trim)
            .filter(|e| !e.is_empty())
            .enumerate()
            .map(|(i, e)| {
                let (role, token) = e.split_once(':').ok_or_else(|| format!("entry {}: want ROLE:TOKEN", i + 1))?;
                Ok((role.trim().parse()?, token.trim().to_string()))
            })
            .collect()
    }

    /// Whether a server on `addr` must have tokens before it may start:
    /// it has none, `addr` is beyond loopback, and it was not told to
    /// serve open.
    pub fn wanted_on(&self, addr: SocketAddr) -> bool {
        self.open() && !addr.ip().is_loopback() && !self.insecure_no_auth
    }

    /// Why the server must not start on `addr` with these settings, if it
    /// must not.
    pub fn refusal(&self, addr: SocketAddr) -> Option<String> {
        self.wanted_on(addr).then(|| {
            format!(
                "refusing to listen on {addr} with no API tokens: anyone who can reach it could drive and delete every session. \
                 Give tokens (--tokens-file FILE, or FORMATION_TOKENS=role:token,...), have the first start make one \
                 (--auto-tokens-file FILE), listen on a loopback address (127.0.0.1), or pass --insecure-no-auth true \
                 to serve it open anyway"
            )
        })
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The tokens `a` gives (from the file and the list), and whether an
/// open server may listen beyond loopback.
pub(super) fn checked(a: &ServeArgs) -> Result<Auth, ConfigError> {
    let mut tokens = Vec::new();
    if let Some(path) = &a.tokens_file {
        let text = std::fs::read_to_string(path).map_err(|e| bad("tokens_file", format!("{}: {e}", path.display())))?;
        tokens.extend(Auth::parse_lines(&text, &path.display().to_string()).map_err(|e| bad("tokens_file", e))?);
    }
    if let Some(list) = &a.tokens {
        tokens.extend(Auth::parse_list(list).map_err(|e| bad("tokens", e))?);
    }
    let mut auth = Auth::new(tokens).map_err(|e| bad("tokens", e))?;
    auth.insecure_no_auth = a.insecure_no_auth.unwrap_or(false);
    Ok(auth)
}
