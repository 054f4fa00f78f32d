//! The `formation-server` binary itself: it starts with its demo session,
//! documents every setting in `--help`, answers its own health check, and
//! shuts down cleanly on SIGTERM with clients attached.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_formation-server");

#[test]
fn help_documents_every_setting() {
    let out = Command::new(BIN).arg("--help").output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).unwrap();
    for setting in [
        "--listen",
        "--config",
        "--no-demo",
        "--max-sessions",
        "--max-vehicles",
        "--max-obstacles",
        "--max-vertices",
        "--max-waypoints",
        "--min-rate-hz",
        "--max-rate-hz",
        "--max-real-time-factor",
        "--max-body-bytes",
        "--max-ws-message-bytes",
        "--commands-per-second",
        "--max-clients-per-session",
        "--max-advance-steps",
        "--max-frame-rate-hz",
        "--ws-stall-timeout",
        "--ws-ping-interval",
        "--ws-default-frame-rate-hz",
        "--late-tick-threshold-ms",
        "--fault-injection",
        "--log-json",
        "--log-format",
        "--auto-tokens-file",
        "--recordings-dir",
        "--no-record",
        "--record-rate-hz",
        "--scene-forces",
        "--recording-max-bytes",
        "--recording-max-seconds",
        "--origins",
        "--allowed-hosts",
        "--tokens-file",
        "--tokens",
        "--insecure-no-auth",
        "--step-threads",
        "--recording-compression",
        "--nats-url",
        "--node-name",
        "--nats-creds",
        "--nats-ca",
        "--nats-cert",
        "--nats-key",
        "--nats-connect-timeout",
        "--nats-log-mib",
        "--history-mib",
        "--history-total-mib",
    ] {
        assert!(help.contains(setting), "--help lacks {setting}");
        let env = format!("FORMATION_{}", setting.trim_start_matches("--").replace('-', "_").to_uppercase());
        assert!(help.contains(&env), "--help lacks {env}");
    }
    // A bad setting is refused before anything starts, naming it.
    let out = Command::new(BIN)
        .args(["--listen", "127.0.0.1:0", "--min-rate-hz", "9", "--max-rate-hz", "3"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("min_rate_hz"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn starts_with_the_demo_and_stops_on_sigterm() {
    let mut child = Command::new(BIN)
        .args(["--listen", "127.0.0.1:0", "--recordings-dir"])
        .arg(common::temp_dir("binary-recordings"))
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    let base = first.rsplit_once("listening on ").unwrap().1.to_string();
    let printed: Vec<String> = lines.by_ref().take(6).map(|l| l.unwrap()).collect();
    assert!(printed.iter().any(|l| l.contains("demo session") && l.contains("/v1/sessions/1")), "{printed:?}");
    let addr = base.trim_start_matches("http://").to_string();

    let sessions: serde_json::Value = reqwest::get(format!("{base}/v1/sessions")).await.unwrap().json().await.unwrap();
    assert_eq!(sessions.as_array().unwrap().len(), 1);
    assert!(sessions[0]["name"].as_str().unwrap().contains("demo"));
    assert_eq!(sessions[0]["status"], "running");
    let ok = Command::new(BIN).args(["healthcheck", "--url", &addr]).status().unwrap();
    assert!(ok.success());

    let (stream, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/v1/sessions/1/ws")).await.unwrap();
    let mut client = common::Ws { stream };
    assert!(client.next_of("state", Duration::from_secs(5)).await.is_some());
    formation_server::os::terminate(child.id()).unwrap();
    let t = Instant::now();
    assert_eq!(client.close_code(Duration::from_secs(10)).await, Some(1001));
    let status = common::eventually_blocking("the server exits after SIGTERM", Duration::from_secs(10), || {
        child.try_wait().unwrap()
    });
    assert!(t.elapsed() < Duration::from_secs(10));
    assert!(status.success(), "{status:?}");
    let down = Command::new(BIN).args(["healthcheck", "--url", &addr]).status().unwrap();
    assert!(!down.success());
}

#[test]
fn the_binary_prunes_a_recordings_folder_that_starts_over_budget() {
    // Five finished recordings of 100 kB, oldest first, in a folder whose
    // budget is 250 kB: the binary deletes the three oldest at start-up,
    // before any session of its own has written a byte.
    let dir = common::temp_dir("over-budget");
    let names: Vec<String> = (0..5).map(|i| format!("session-{}-{}.mcap", 90 + i, 1_000 + i)).collect();
    for n in &names {
        std::fs::write(dir.join(n), vec![0u8; 100_000]).unwrap();
        // Distinct modification times, so that "oldest" is well defined.
        std::thread::sleep(Duration::from_millis(20));
    }
    let mine = dir.join("notes.txt");
    std::fs::write(&mine, vec![0u8; 500_000]).unwrap();
    let mut child = Command::new(BIN)
        .args([
            "--listen",
            "127.0.0.1:0",
            "--no-demo",
            "true",
            "--recordings-max-total-bytes",
            "250000",
            "--recordings-dir",
        ])
        .arg(&dir)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let left = common::eventually_blocking("the oldest three are deleted", Duration::from_secs(20), || {
        let left: Vec<String> = names.iter().filter(|n| dir.join(n).exists()).cloned().collect();
        (left.len() <= 2).then_some(left)
    });
    formation_server::os::terminate(child.id()).unwrap();
    assert!(child.wait().unwrap().success());
    assert_eq!(left, names[3..].to_vec(), "the newest two are kept, the oldest three deleted");
    assert!(mine.exists(), "a file that is not one of ours is never touched");
}

/// Reads the lines the server prints before serving: the first (where it
/// listens) and the rest up to the health line.
fn printed(child: &mut std::process::Child) -> (String, Vec<String>) {
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    let mut rest = Vec::new();
    for line in lines.by_ref() {
        let line = line.unwrap();
        let done = line.contains("health, metrics");
        rest.push(line);
        if done {
            break;
        }
    }
    std::thread::spawn(move || for _ in lines {});
    (first, rest)
}

fn sigterm_and_wait(child: &mut std::process::Child) -> std::process::ExitStatus {
    formation_server::os::terminate(child.id()).unwrap();
    child.wait().unwrap()
}

/// A server beyond loopback with no tokens and `--auto-tokens-file`, as
/// the container image runs it: the first start makes an admin token,
/// keeps it in the file (mode 0600), prints it once with the dashboard's
/// URL that carries it, and the API wants it; the next start reads the
/// same file and prints where it is instead. Logs to a pipe carry no
/// colour codes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_first_start_beyond_loopback_makes_and_prints_an_admin_token() {
    let dir = common::temp_dir("auto-tokens");
    let file = dir.join("data").join("tokens");
    let start = || {
        Command::new(BIN)
            .args(["--listen", "0.0.0.0:0", "--no-demo", "--recordings-dir"])
            .arg(dir.join("recordings"))
            .arg("--auto-tokens-file")
            .arg(&file)
            .env("RUST_LOG", "info")
            .env_remove("NO_COLOR")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let mut child = start();
    let (first, lines) = printed(&mut child);
    let port = first.rsplit_once(':').unwrap().1.to_string();
    assert!(first.contains("listening on http://0.0.0.0:"), "{first}");
    let token = lines
        .iter()
        .find_map(|l| l.strip_prefix("  admin token      "))
        .unwrap_or_else(|| panic!("no token in {lines:?}"))
        .to_string();
    assert_eq!(token.len(), 48, "{token}");
    let dashboard = format!("  dashboard        http://127.0.0.1:{port}/#access_token={token}");
    assert!(lines.iter().any(|l| l.starts_with(&dashboard)), "{lines:?}");
    assert!(lines.iter().any(|l| l.contains(&file.display().to_string())), "{lines:?}");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(&file).unwrap().permissions().mode() & 0o777, 0o600);
    }
    let base = format!("http://127.0.0.1:{port}");
    let http = reqwest::Client::new();
    let status = |t: Option<String>| {
        let mut req = http.get(format!("{base}/v1/sessions"));
        if let Some(t) = t {
            req = req.bearer_auth(t);
        }
        async move { req.send().await.unwrap().status().as_u16() }
    };
    assert_eq!(status(None).await, 401);
    assert_eq!(status(Some(token.clone())).await, 200);
    assert!(sigterm_and_wait(&mut child).success());
    let mut logs = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut logs).unwrap();
    assert!(logs.contains("auto tokens file") && !logs.contains(&token), "the token is never logged: {logs}");
    assert!(!logs.contains('\u{1b}'), "colour codes in logs to a pipe: {logs:?}");

    let mut again = start();
    let (_, lines) = printed(&mut again);
    assert!(!lines.iter().any(|l| l.contains(&token)), "printed twice: {lines:?}");
    assert!(
        lines.iter().any(|l| l.starts_with("  API tokens       in ") && l.contains("made on the first start")),
        "{lines:?}"
    );
    let port =
        lines.iter().find_map(|l| l.split("http://127.0.0.1:").nth(1)).unwrap().split('/').next().unwrap().to_string();
    let base = format!("http://127.0.0.1:{port}");
    let code = http.get(format!("{base}/v1/sessions")).bearer_auth(&token).send().await.unwrap().status().as_u16();
    assert_eq!(code, 200);
    assert!(sigterm_and_wait(&mut again).success());
}

/// `--log-format json` writes one JSON object a line; a format it does
/// not know, or one that disagrees with `--log-json`, is refused naming
/// the setting.
#[test]
fn logs_as_json_lines_on_request() {
    let dir = common::temp_dir("json-logs");
    let mut child = Command::new(BIN)
        .args(["--listen", "127.0.0.1:0", "--no-demo", "--log-format", "json", "--recordings-dir"])
        .arg(&dir)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let _ = printed(&mut child);
    assert!(sigterm_and_wait(&mut child).success());
    let mut logs = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut logs).unwrap();
    let lines: Vec<&str> = logs.lines().collect();
    assert!(lines.len() >= 2, "{logs}");
    for line in lines {
        let v: serde_json::Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"));
        assert!(v["level"].is_string() && v["fields"].is_object(), "{line}");
    }
    for args in [&["--log-format", "yaml"][..], &["--log-format", "json", "--log-json", "false"]] {
        let out = Command::new(BIN).args(["--listen", "127.0.0.1:0"]).args(args).output().unwrap();
        assert!(!out.status.success());
        let said = String::from_utf8_lossy(&out.stderr);
        assert!(said.contains("log_format"), "{said}");
    }
}

/// On a terminal the text logs are coloured, unless NO_COLOR is set
/// (https://no-color.org); `script` (util-linux) gives the server a
/// terminal.
#[test]
fn logs_are_coloured_only_on_a_terminal_without_no_color() {
    let dir = common::temp_dir("colour");
    let run = |no_color: Option<&str>| {
        let line = format!("timeout -s TERM 3 {BIN} --listen 127.0.0.1:0 --no-demo --recordings-dir {}", dir.display());
        let mut cmd = Command::new("script");
        cmd.args(["-qec", &line, "/dev/null"]).env("RUST_LOG", "info").stdin(Stdio::null());
        match no_color {
            Some(v) => cmd.env("NO_COLOR", v),
            None => cmd.env_remove("NO_COLOR"),
        };
        let out = cmd.output().expect("script (util-linux) runs");
        let text = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(text.contains("server stopped"), "the server's logs did not come through the terminal: {text}");
        text.contains("\u{1b}[")
    };
    assert!(run(None), "no colour on a terminal");
    assert!(!run(Some("1")), "colour on a terminal with NO_COLOR=1");
    assert!(run(Some("")), "an empty NO_COLOR turns colour off, which the convention says it must not");
}
