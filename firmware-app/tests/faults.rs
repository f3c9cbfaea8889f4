//! The fault matrix, command-line side: signals in any state, refusals at start that name the
//! key to change, a router that is not there. The library side is `tests/tests/faults.rs`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_endo-edge"));
    c.current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."));
    c.env("RUST_LOG", "info");
    c
}

fn write(path: &Path, text: &str) -> PathBuf {
    std::fs::write(path, text).expect("write");
    path.to_path_buf()
}

/// A small simulated configuration with `extra` appended, publishing on a loopback port the
/// system picks.
fn config(dir: &Path, extra: &str) -> PathBuf {
    let zenoh = write(
        &dir.join("zenoh.json5"),
        "{ mode: \"peer\", listen: { endpoints: [\"tcp/127.0.0.1:0\"] }, scouting: { multicast: { enabled: false } } }",
    );
    write(
        &dir.join("c.toml"),
        &format!(
            "[source]\nwidth = 160\nheight = 120\n[stats]\nstatus_interval_s = 0.2\n[publish]\nzenoh_config = {:?}\n{extra}",
            zenoh.display().to_string()
        ),
    )
}

fn text(out: &Output) -> (String, String) {
    (String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// Runs `endo-edge ARGS --config CFG` to its end: the exit code and what it wrote to stderr.
fn run_with(args: &[&str], cfg: &Path) -> (Option<i32>, String) {
    let out = bin().args(args).arg("--config").arg(cfg).output().expect("runs");
    (out.status.code(), text(&out).1)
}

fn sigterm(child: &Child) {
    // The shell's built-in `kill`: no procps package needed.
    let killed = Command::new("sh").args(["-c", &format!("kill -TERM {}", child.id())]).status().expect("sh runs");
    assert!(killed.success());
}

/// Waits at most `limit` for the child; kills it and fails when it is still running.
fn wait_at_most(child: &mut Child, limit: Duration) -> (std::process::ExitStatus, Duration) {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().expect("wait") {
            return (s, t0.elapsed());
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("endo-edge still running {limit:?} after SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A recording of two frames 50 s apart.
fn gap_recording(dir: &Path) -> PathBuf {
    let rec = dir.join("rec");
    std::fs::create_dir_all(rec.join("frames")).expect("dir");
    let mut index = String::new();
    for (seq, t_s) in [(0u64, 0u64), (1, 50)] {
        let name = format!("frames/{seq:08}.png");
        image::RgbImage::from_pixel(160, 120, image::Rgb([120, 80, 70])).save(rec.join(&name)).expect("png");
        index.push_str(&format!("{seq}\t{}\t{name}\n", t_s * 1_000_000_000));
    }
    write(&rec.join("index.tsv"), &index);
    rec
}

#[test]
fn sigterm_stops_within_two_seconds_even_while_a_recording_waits_out_a_gap() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let rec = gap_recording(tmp.path());
    let cfg = config(
        tmp.path(),
        &format!("[replay]\ndir = {:?}\nmax_gap_s = 60.0\n[odometry]\nenabled = false\n", rec.display().to_string()),
    );
    let body = std::fs::read_to_string(&cfg).expect("read").replace("[source]\n", "[source]\nkind = \"replay\"\n");
    write(&cfg, &body);
    let mut child =
        bin().args(["run", "--config"]).arg(&cfg).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().expect("starts");
    // Running and waiting for the second frame, 50 s away.
    std::thread::sleep(Duration::from_millis(2500));
    assert!(child.try_wait().expect("wait").is_none(), "still waiting for the recorded time");
    sigterm(&child);
    let (status, took) = wait_at_most(&mut child, Duration::from_secs(15));
    assert!(status.success(), "a clean stop: {status:?}");
    // The promise is 2 s; the bound is loose for slow machines, the figure is in RELIABILITY.md.
    assert!(took < Duration::from_secs(5), "stopped {took:?} after SIGTERM");
}

#[test]
fn a_second_signal_exits_at_once() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = config(tmp.path(), "");
    let mut child =
        bin().args(["run", "--config"]).arg(&cfg).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().expect("starts");
    std::thread::sleep(Duration::from_millis(1500));
    // Two signals in one shell command: the second arrives while the first stop drains.
    let killed = Command::new("sh")
        .args(["-c", &format!("kill -TERM {0}; kill -TERM {0}", child.id())])
        .status()
        .expect("sh runs");
    assert!(killed.success());
    let (status, _) = wait_at_most(&mut child, Duration::from_secs(15));
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut err);
    }
    // Either the second signal ended it (130, and it says so) or the first stop was done
    // before the second arrived (0).
    match status.code() {
        Some(130) => assert!(err.contains("second signal; exiting now"), "{err}"),
        Some(0) => {}
        other => panic!("exit {other:?}: {err}"),
    }
}

#[test]
fn an_unlisted_model_is_refused_unless_allowed() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let own = tmp.path().join("my-depth.onnx");
    std::fs::copy(Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/depth/depth-sim-half16-160x120.onnx"), &own)
        .expect("copy");
    let depth =
        format!("[depth]\nkind = \"model\"\nmodel = {:?}\n[pipeline]\npool_frames = 20\n", own.display().to_string());
    let args = ["run", "--lockstep", "--frames", "3", "--no-publish"];
    let (code, err) = run_with(&args, &config(tmp.path(), &depth));
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("depth.model") && err.contains("my-depth.onnx") && err.contains("models.allow_unlisted = true"),
        "{err}"
    );
    let (code, err) = run_with(&args, &config(tmp.path(), &format!("{depth}[models]\nallow_unlisted = true\n")));
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("not listed in a MANIFEST.toml"), "loaded with a warning: {err}");
}

#[test]
fn listening_beyond_loopback_without_tls_is_refused_unless_allowed() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let port = tests::free_port();
    let listen = format!("tcp/0.0.0.0:{port}");
    let args = ["run", "--lockstep", "--frames", "3", "--zenoh-listen", &listen];
    let (code, err) = run_with(&args, &config(tmp.path(), ""));
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains(&format!("listens on {listen} without TLS")) && err.contains("publish.allow_plaintext"),
        "{err}"
    );
    let (code, err) = run_with(&args, &config(tmp.path(), "allow_plaintext = true\n"));
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("LISTENING WITHOUT TLS"), "warned loudly: {err}");
}

#[test]
fn a_config_over_the_memory_limit_is_refused_at_check_and_at_start() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = config(tmp.path(), "[limits]\nmax_memory_mib = 8\n");
    for args in [vec!["check-config"], vec!["run", "--frames", "1", "--config"]] {
        let out = bin().args(&args).arg(&cfg).output().expect("runs");
        let (_, err) = text(&out);
        assert!(!out.status.success(), "{args:?}: {err}");
        assert!(err.contains("over the limit of 8 MiB (limits.max_memory_mib)"), "{args:?}: {err}");
        assert!(err.contains("pipeline.pool_frames"), "names the keys: {err}");
    }
    let ok = config(tmp.path(), "");
    let out = bin().arg("check-config").arg(&ok).output().expect("runs");
    let (stdout, err) = text(&out);
    assert!(out.status.success(), "{err}");
    assert!(stdout.contains("needs an estimated") && stdout.contains("frame pool"), "{stdout}");
}

#[test]
fn without_its_router_the_appliance_runs_and_says_no_router() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let port = tests::free_port();
    let zenoh = write(
        &tmp.path().join("client.json5"),
        &format!(
            "{{ mode: \"client\", connect: {{ endpoints: [\"tcp/127.0.0.1:{port}\"], exit_on_failure: false }}, \
             scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }} }}"
        ),
    );
    let cfg = write(
        &tmp.path().join("client.toml"),
        &format!(
            "[source]\nwidth = 160\nheight = 120\n[stats]\nstatus_interval_s = 0.2\n[publish]\nzenoh_config = {:?}\n",
            zenoh.display().to_string()
        ),
    );
    let out = bin().args(["run", "--seconds", "2", "--config"]).arg(&cfg).output().expect("runs");
    let (stdout, err) = text(&out);
    assert!(out.status.success(), "runs without its router: {err}");
    assert!(err.contains("no router"), "the status says so: {err}");
    assert!(stdout.contains("frames") || stdout.contains("completed"), "{stdout}");
}
