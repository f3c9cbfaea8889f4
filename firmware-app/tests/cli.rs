//! The `endo-edge` command line, end to end: exit codes, messages, statistics, signals, export.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_endo-edge"));
    c.current_dir(repo_root());
    c.env("RUST_LOG", "warn");
    c
}

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A small, fast simulated configuration written to `dir`. It publishes like the default, on a
/// loopback port the system picks, so that tests running at once do not share one.
fn small_config(dir: &Path, extra: &str) -> PathBuf {
    let path = dir.join("small.toml");
    let zenoh = dir.join("zenoh.json5");
    std::fs::write(
        &zenoh,
        "{ mode: \"peer\", listen: { endpoints: [\"tcp/127.0.0.1:0\"] }, scouting: { multicast: { enabled: false } } }",
    )
    .expect("write zenoh config");
    std::fs::write(
        &path,
        format!(
            "[source]\nwidth = 160\nheight = 120\nfps = 30.0\n[stats]\nstatus_interval_s = 0.2\n\
             [publish]\nzenoh_config = {:?}\n{extra}",
            zenoh.display().to_string()
        ),
    )
    .expect("write config");
    path
}

/// Every line `out` writes, sent as it comes; the thread returns all of them once `out` closes.
fn forward_lines(
    out: impl std::io::Read + Send + 'static,
) -> (std::sync::mpsc::Receiver<String>, std::thread::JoinHandle<String>) {
    use std::io::BufRead;
    let (tx, rx) = std::sync::mpsc::channel();
    let handle = std::thread::spawn(move || {
        let mut all = String::new();
        for line in std::io::BufReader::new(out).lines().map_while(Result::ok) {
            all.push_str(&line);
            all.push('\n');
            let _ = tx.send(line);
        }
        all
    });
    (rx, handle)
}

#[test]
fn run_publishes_and_subscribe_writes_the_map_trajectory_and_latency() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = small_config(tmp.path(), "");
    let port = tests::free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let out = tmp.path().join("received");
    let sub = bin()
        .args(["subscribe", "--connect", &endpoint, "--until-gone", "--seconds", "120", "--json", "--out"])
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("subscriber starts");
    // Real time for 4 s: the subscriber connects within its first retry, then sees it all.
    let stats = tmp.path().join("stats.json");
    let run = bin()
        .args(["run", "--seconds", "4", "--zenoh-listen", &endpoint, "--config"])
        .arg(&cfg)
        .arg("--stats-json")
        .arg(&stats)
        .output()
        .expect("runs");
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let run_out = String::from_utf8_lossy(&run.stdout);
    assert!(run_out.contains("publish: "), "{run_out}");
    let sub = sub.wait_with_output().expect("subscriber ends when the tower goes");
    let text = String::from_utf8_lossy(&sub.stdout);
    assert!(sub.status.success(), "{text}\n{}", String::from_utf8_lossy(&sub.stderr));
    assert!(text.contains("capture->receipt p50"), "{text}");
    let r: serde_json::Value = serde_json::from_str(text.lines().last().expect("json line")).expect("json");
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    let published = &json["publish"];
    assert!(published["mesh_sent"].as_u64().unwrap_or(0) >= 1, "{published}");
    assert!(published["status_sent"].as_u64().unwrap_or(0) >= 2, "status once a second: {published}");
    assert_eq!(r["devices"], serde_json::json!(["tower-1"]));
    assert_eq!(r["chunks"].as_u64(), json["map"]["chunks"].as_u64(), "{r}");
    assert_eq!(r["invalid"], 0);
    assert!(r["status"].as_u64().unwrap_or(0) >= 1, "{r}");
    let dev = out.join("tower-1");
    for f in ["mesh.glb", "mesh.ply", "trajectory.tum", "status.json"] {
        assert!(dev.join(f).is_file(), "{f} written");
    }
    let status: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dev.join("status.json")).expect("status")).expect("json");
    for k in ["fps", "latency_ms", "drops", "tracking", "publish"] {
        assert!(status.get(k).is_some(), "status has `{k}`: {status}");
    }
    assert!(out.join("latency.json").is_file());
}

#[test]
fn a_malformed_zenoh_config_stops_run_with_the_file_named() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let zenoh = tmp.path().join("bad-zenoh.json5");
    std::fs::write(&zenoh, "{ mode: \"peer\",, listen: }").expect("write");
    let cfg = tmp.path().join("c.toml");
    std::fs::write(&cfg, format!("[publish]\nzenoh_config = {:?}\n", zenoh.display().to_string())).expect("write");
    let out = bin().args(["run", "--frames", "5", "--config"]).arg(&cfg).output().expect("runs");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("c.toml: key `publish.zenoh_config`") && err.contains("bad-zenoh.json5"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn check_config_accepts_the_shipped_files() {
    for f in ["config/sim.toml", "config/v4l2.toml", "config/replay-phantom.toml", "config/replay-real.toml"] {
        let out = bin().args(["check-config", f]).output().expect("runs");
        assert!(out.status.success(), "{f}: {}", String::from_utf8_lossy(&out.stderr));
    }
}

#[test]
fn check_config_names_file_key_and_range() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "[pipeline]\npool_frames = 200\n").expect("write");
    let out = bin().arg("check-config").arg(&bad).output().expect("runs");
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.toml") && err.contains("`pipeline.pool_frames` = 200") && err.contains("3 to 64"),
        "{err}"
    );

    let out = bin().args(["check-config", "/nonexistent.toml"]).output().expect("runs");
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent.toml: cannot read"), "{err}");
    assert_eq!(err.matches("(os error 2)").count(), 1, "{err}");
}

#[test]
fn run_writes_statistics_per_stage() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = small_config(tmp.path(), "");
    let stats = tmp.path().join("stats.json");
    let mesh = tmp.path().join("map.glb");
    let out = bin()
        .args(["run", "--lockstep", "--frames", "60", "--config"])
        .arg(&cfg)
        .arg("--stats-json")
        .arg(&stats)
        .arg("--mesh-out")
        .arg(&mesh)
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("60 frames") && stdout.contains("enhance-bicubic"), "{stdout}");
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    assert_eq!(json["completed"], 60);
    assert_eq!(json["dropped_total"], 0);
    let stages: Vec<&str> =
        json["stages"].as_array().expect("stages").iter().filter_map(|s| s["name"].as_str()).collect();
    assert_eq!(stages, ["capture", "preprocess", "track", "enhance-bicubic", "map"]);
    assert!(json["map"]["fused"].as_u64().unwrap_or(0) >= 1, "{}", json["map"]);
    assert!(json["map"]["vertices"].as_u64().unwrap_or(0) > 0, "{}", json["map"]);
    let g = gltf::Gltf::open(&mesh).expect("the mesh written at exit is valid glTF");
    assert_eq!(g.meshes().count() as u64, json["map"]["chunks"].as_u64().unwrap_or(0));
    // The tracker's counters: every frame tracked on the simulator, some keyframes.
    assert_eq!(json["tracking"]["tracked"].as_u64().unwrap_or(0) + json["tracking"]["lost"].as_u64().unwrap_or(0), 60);
    assert!(json["tracking"]["tracked"].as_u64().unwrap_or(0) >= 55, "{}", json["tracking"]);
    assert!(json["tracking"]["keyframes"].as_u64().unwrap_or(0) >= 1);
    // Every keyframe but each segment's first is counted under the rule that made it.
    let reasons = json["tracking"]["keyframe_reasons"].as_object().expect("keyframe_reasons");
    assert_eq!(
        reasons.values().map(|n| n.as_u64().expect("a count")).sum::<u64>(),
        json["tracking"]["keyframes"].as_u64().unwrap_or(0) - json["tracking"]["segments"].as_u64().unwrap_or(0),
        "{}",
        json["tracking"]
    );
    for s in json["stages"].as_array().expect("stages") {
        assert!(s["latency_us"]["p99"].as_u64().is_some_and(|v| v > 0), "{s}");
        assert!(s["since_capture_us"]["max"].as_u64() >= s["latency_us"]["p50"].as_u64());
    }
}

#[test]
fn sigterm_drains_writes_statistics_and_exits_zero() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = small_config(tmp.path(), "");
    let stats = tmp.path().join("stats.json");
    let mut child = bin()
        .args(["run", "--config"])
        .arg(&cfg)
        .arg("--stats-json")
        .arg(&stats)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("starts");
    std::thread::sleep(Duration::from_millis(1500));
    // The shell's built-in `kill`: no procps package needed.
    let killed = Command::new("sh").args(["-c", &format!("kill -TERM {}", child.id())]).status().expect("sh runs");
    assert!(killed.success());
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("endo-edge did not stop within 20 s of SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "{status:?}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats written")).expect("json");
    assert!(json["completed"].as_u64().is_some_and(|n| n > 5), "{json}");
}

#[test]
fn unavailable_or_missing_inputs_fail_clearly() {
    if !Path::new("/dev/video0").exists() {
        let out = bin().args(["run", "--config", "config/v4l2.toml", "--frames", "1"]).output().expect("runs");
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        if cfg!(feature = "v4l2") {
            assert!(err.contains("/dev/video0: cannot open"), "{err}");
        } else {
            assert!(err.contains("/dev/video0") && err.contains("without the `v4l2` feature"), "{err}");
        }
    }
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = small_config(tmp.path(), "[replay]\ndir = \"/nonexistent/frames\"\n");
    let text = std::fs::read_to_string(&cfg).expect("read").replace("[source]\n", "[source]\nkind = \"replay\"\n");
    std::fs::write(&cfg, text).expect("write");
    let out = bin().arg("run").arg("--config").arg(&cfg).output().expect("runs");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/frames"));
    // A missing model names the file and says the OS's reason once, though the model error
    // also keeps it as its source.
    let cfg = small_config(
        tmp.path(),
        "[pipeline]\npool_frames = 20\n[depth]\nkind = \"model\"\nmodel = \"/nonexistent/depth.onnx\"\n",
    );
    let out = bin().args(["run", "--no-publish", "--frames", "1", "--config"]).arg(&cfg).output().expect("runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("/nonexistent/depth.onnx: cannot read"), "{err}");
    assert_eq!(err.matches("(os error 2)").count(), 1, "{err}");
    // Durations that no clock can hold, and device names that would leave --out, are refused
    // with the argument named (no panic, nothing started).
    let out_dir = tmp.path().join("sub");
    for (key, args) in [
        ("--seconds", vec!["subscribe", "--seconds", "1e20", "--out"]),
        ("--seconds", vec!["subscribe", "--seconds", "NaN", "--out"]),
        ("--device", vec!["subscribe", "--device", "../x", "--out"]),
        ("--seconds", vec!["run", "--no-publish", "--seconds", "1e20", "--config", "config/sim.toml", "--mesh-out"]),
    ] {
        let out = bin().args(&args).arg(&out_dir).output().expect("runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(key) && !err.contains("panicked"), "{args:?}: {err}");
    }
}

#[test]
fn sim_export_writes_a_sequence_outside_tools_can_read() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = small_config(tmp.path(), "");
    let out_dir = tmp.path().join("seq");
    let out = bin()
        .args(["sim-export", "--profile", "push-in", "--seconds", "0.2", "--hr", "2,4", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&out_dir)
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let frames = 6;
    for dir in ["rgb", "depth", "mask", "hr2", "hr4"] {
        let n = std::fs::read_dir(out_dir.join(dir)).expect("dir").count();
        assert_eq!(n, frames, "{dir}");
    }
    let rgb = image::open(out_dir.join("rgb/000000.png")).expect("png").to_rgb8();
    assert_eq!(rgb.dimensions(), (160, 120));
    let hr4 = image::open(out_dir.join("hr4/000005.png")).expect("png");
    assert_eq!((hr4.width(), hr4.height()), (640, 480));
    let depth = image::open(out_dir.join("depth/000003.png")).expect("png").to_luma16();
    let centre = depth.get_pixel(80, 60)[0];
    // 0.1 mm per count: a laparoscopic working distance of a few centimetres.
    assert!((200..1500).contains(&centre), "{centre}");
    let traj = std::fs::read_to_string(out_dir.join("groundtruth.txt")).expect("tum");
    let poses: Vec<Vec<f64>> = traj
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split_whitespace().map(|v| v.parse().expect("number")).collect())
        .collect();
    assert_eq!(poses.len(), frames);
    for p in &poses {
        assert_eq!(p.len(), 8);
        let qn = (p[4] * p[4] + p[5] * p[5] + p[6] * p[6] + p[7] * p[7]).sqrt();
        assert!((qn - 1.0).abs() < 1e-6);
    }
    let k: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("intrinsics.json")).expect("json")).expect("json");
    assert_eq!(k["width"], 160);
    assert_eq!(k["depth_unit_mm"], 0.1);
    assert!(std::fs::read_to_string(out_dir.join("cameras.txt")).expect("colmap").contains("1 PINHOLE 160 120"));
}

#[test]
fn devices_lists_or_says_there_are_none() {
    let out = bin().arg("devices").output().expect("runs");
    if !cfg!(feature = "v4l2") {
        assert!(String::from_utf8_lossy(&out.stderr).contains("without the `v4l2` feature"));
        return;
    }
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("no video capture devices found") || text.contains("/dev/video"), "{text}");
}

#[test]
fn run_records_what_it_captures() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = small_config(tmp.path(), "");
    let rec = tmp.path().join("rec");
    let out = bin()
        .args(["run", "--lockstep", "--frames", "12", "--config"])
        .arg(&cfg)
        .arg("--record")
        .arg(&rec)
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let index = std::fs::read_to_string(rec.join("index.tsv")).expect("index");
    assert_eq!(index.lines().filter(|l| !l.starts_with('#')).count(), 12);
    // Recording again into the same directory is refused, naming it.
    let out =
        bin().args(["run", "--frames", "1", "--config"]).arg(&cfg).arg("--record").arg(&rec).output().expect("runs");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("already holds a recording"));
}

#[test]
fn mesh_export_writes_a_valid_glb_and_ply() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let glb = tmp.path().join("map.glb");
    let cfg = tmp.path().join("m.toml");
    std::fs::write(&cfg, "[source]\nwidth = 320\nheight = 240\n").expect("write");
    let out = bin()
        .args(["mesh-export", "--seconds", "3", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&glb)
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let g = gltf::Gltf::open(&glb).expect("valid glTF 2.0");
    let chunks: Vec<String> =
        g.nodes().filter(|n| n.mesh().is_some()).filter_map(|n| n.name().map(String::from)).collect();
    assert!(!chunks.is_empty() && chunks.iter().all(|n| n.starts_with("chunk ")), "{chunks:?}");
    let root = g.nodes().find(|n| n.name() == Some("endo-world")).expect("root node");
    assert_eq!(root.children().count(), chunks.len());

    let ply = tmp.path().join("map.ply");
    let out = bin()
        .args(["mesh-export", "--seconds", "3", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&ply)
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let head = std::fs::read(&ply).expect("ply");
    assert!(head.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
}

#[test]
fn mesh_eval_measures_the_mesh_against_the_truth() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = tmp.path().join("m.toml");
    std::fs::write(&cfg, "[source]\nwidth = 320\nheight = 240\n").expect("write");
    let kf = tmp.path().join("kf.txt");
    let out = bin()
        .args(["mesh-eval", "--seconds", "4", "--json", "--config"])
        .arg(&cfg)
        .arg("--keyframes-out")
        .arg(&kf)
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let j: serde_json::Value = serde_json::from_str(stdout.lines().last().expect("a line")).expect("JSON last");
    for key in ["vertices", "faces", "chamfer_mm", "fscore_1mm", "fscore_2mm", "density_per_cm2"] {
        assert!(j[key].is_number(), "{key} missing: {j}");
    }
    assert!(j["fscore_2mm"].as_f64().unwrap_or(0.0) > 0.9, "{j}");
    assert!(j["chamfer_mm"].as_f64().unwrap_or(9.0) < 1.0, "{j}");
    let frames: Vec<u64> = std::fs::read_to_string(&kf).expect("list").lines().filter_map(|l| l.parse().ok()).collect();
    assert_eq!(frames.len() as u64, j["map"]["fused"].as_u64().unwrap_or(0));

    // What is not available, or broken, is refused with a clear message.
    let no_model = tmp.path().join("no-model.toml");
    std::fs::write(&no_model, "[enhancer]\nmodel = \"/nonexistent/sr.onnx\"\n").expect("write");
    let out = bin()
        .args(["mesh-eval", "--seconds", "1", "--enhancer", "omdf-sr", "--config"])
        .arg(&no_model)
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("enhancer.model") && err.contains("/nonexistent/sr.onnx"), "{err}");
    let bad = tmp.path().join("bad.ply");
    std::fs::write(&bad, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n").expect("write");
    let out = bin()
        .args(["mesh-eval", "--seconds", "1", "--config"])
        .arg(&cfg)
        .arg("--mesh")
        .arg(&bad)
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.ply") && err.contains("x, y, z"), "{err}");
    // One triangle a kilometre across: refused before any memory is taken for its samples.
    let giant = tmp.path().join("giant.ply");
    let ply = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
               element face 1\nproperty list uchar int vertex_indices\nend_header\n\
               0 0 0\n1000000 0 0\n0 1000000 0\n3 0 1 2\n";
    std::fs::write(&giant, ply).expect("write");
    let out = bin()
        .args(["mesh-eval", "--seconds", "1", "--config"])
        .arg(&cfg)
        .arg("--mesh")
        .arg(&giant)
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("giant.ply") && err.contains("points"), "{err}");
}

#[test]
fn mesh_eval_views_compare_the_textured_map_with_the_true_view_of_held_out_poses() {
    let tmp = tempfile::tempdir().expect("tempdir");
    // Even light, a still wall and no tool: a surface point looks the same from every pose.
    let scene = "[source]\nwidth = 320\nheight = 240\n[sim]\nflat_light = true\nbreathing = false\ntool = false\n";
    let atlas = tmp.path().join("atlas.toml");
    std::fs::write(&atlas, scene).expect("write");
    let plain = tmp.path().join("plain.toml");
    std::fs::write(&plain, format!("{scene}[mesh]\ntexture = \"vertex-colours\"\n")).expect("write");
    let pngs = tmp.path().join("views");
    let eval = |cfg: &Path, enhancer: &str, out: Option<&Path>| -> serde_json::Value {
        let mut c = bin();
        c.args(["mesh-eval", "--seconds", "8", "--profile", "fast-pan", "--poses", "gt", "--json"])
            .args(["--enhancer", enhancer, "--views", "3", "--views-after", "1", "--config"])
            .arg(cfg);
        if let Some(dir) = out {
            c.arg("--views-out").arg(dir);
        }
        let out = c.output().expect("runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(stdout.contains("held-out poses"), "{stdout}");
        serde_json::from_str(stdout.lines().last().expect("a line")).expect("JSON last")
    };
    let mean = |j: &serde_json::Value, key: &str| -> f64 {
        let v = j["views"].as_array().expect("views");
        assert!(!v.is_empty(), "no view compared: {j}");
        v.iter().map(|x| x[key].as_f64().expect("a number")).sum::<f64>() / v.len() as f64
    };
    let bicubic = eval(&atlas, "bicubic", Some(&pngs));
    let none = eval(&atlas, "none", None);
    let colours = eval(&plain, "bicubic", None);
    // The map covers the views, and its atlases draw nearly all of it.
    assert!(mean(&bicubic, "compared") > 0.8 && mean(&bicubic, "textured") > 0.95, "{bicubic}");
    assert!(mean(&colours, "textured") == 0.0, "{colours}");
    // Atlases from the x2 keyframes come closer to the x2 truth than from the x1 frames, and
    // far closer than one colour per vertex.
    let (b, n, c) = (mean(&bicubic, "psnr_y"), mean(&none, "psnr_y"), mean(&colours, "psnr_y"));
    assert!(b > 30.0 && b > n && n > c + 2.0, "PSNR-Y: bicubic atlas {b}, x1 atlas {n}, vertex colours {c}");
    assert!(mean(&bicubic, "ssim_y") > mean(&colours, "ssim_y"), "{bicubic} {colours}");
    // Same keyframes, same geometry: only the textures differ.
    assert_eq!(bicubic["faces"], none["faces"]);
    let seqs: Vec<u64> = bicubic["views"].as_array().expect("views").iter().filter_map(|v| v["seq"].as_u64()).collect();
    for s in &seqs {
        for what in ["map", "truth"] {
            let png = pngs.join(format!("view-{s:06}-{what}.png"));
            let img = image::open(&png).unwrap_or_else(|e| panic!("{}: {e}", png.display()));
            assert_eq!((img.width(), img.height()), (640, 480));
        }
    }
    // The views are of the map's own chunks: with another mesh they are refused.
    let out = bin()
        .args(["mesh-eval", "--seconds", "1", "--views", "2", "--mesh", "x.ply", "--config"])
        .arg(&atlas)
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--views"));
}

#[test]
fn sr_eval_prints_psnr_and_ssim_per_image_and_as_json() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("hr");
    std::fs::create_dir_all(&dir).expect("dir");
    let img =
        image::RgbImage::from_fn(96, 80, |x, y| image::Rgb([(x * 2) as u8, (y * 3) as u8, ((x * y) % 256) as u8]));
    img.save(dir.join("a.png")).expect("png");
    let model = "models/omdf_sr/omdf-sr-lite-x2-248x328.int8.onnx";
    let out = bin().args(["sr-eval", "--model", model, "--json", "--images"]).arg(&dir).output().expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("a.png") && stdout.contains("over bicubic"), "{stdout}");
    let j: serde_json::Value = serde_json::from_str(stdout.lines().last().expect("json")).expect("json");
    for k in ["bicubic_psnr", "model_psnr", "psnr_gain_db", "bicubic_ssim", "model_ssim", "lanczos_psnr"] {
        assert!(j[k].is_number(), "{k}: {j}");
    }
    assert_eq!(j["images"], 1);
    let gain = j["model_psnr"].as_f64().unwrap_or(0.0) - j["bicubic_psnr"].as_f64().unwrap_or(0.0);
    assert!((gain - j["psnr_gain_db"].as_f64().unwrap_or(99.0)).abs() < 1e-9);

    let out = bin().args(["sr-eval", "--model", "/nonexistent/m.onnx", "--sim", "1"]).output().expect("runs");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/m.onnx"));
    let out = bin().args(["sr-eval", "--model", model, "--scale", "4", "--sim", "1"]).output().expect("runs");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("upscales x2"));
}

#[test]
fn run_refines_keyframe_textures_with_omdf_sr_off_the_frame_path() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = small_config(tmp.path(), "[enhancer]\nkind = \"omdf-sr\"\n");
    let stats = tmp.path().join("stats.json");
    let mesh = tmp.path().join("mesh.glb");
    let out = bin()
        .args(["run", "--frames", "40", "--lockstep", "--no-publish", "--config"])
        .arg(&cfg)
        .arg("--stats-json")
        .arg(&stats)
        .arg("--mesh-out")
        .arg(&mesh)
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    // No enhance stage in the frame pipeline: the network runs beside the mapper.
    let stages: Vec<&str> =
        json["stages"].as_array().expect("stages").iter().filter_map(|s| s["name"].as_str()).collect();
    assert!(!stages.iter().any(|s| s.starts_with("enhance")), "{stages:?}");
    let map = &json["map"];
    let r = &map["refiner"];
    assert!(r["name"].as_str().is_some_and(|n| n.starts_with("omdf-sr x2")), "{r}");
    let queued = r["queued"].as_u64().expect("queued");
    assert!(queued >= 1 && queued == map["handed_over"].as_u64().expect("handed over"), "{map}");
    // Lockstep: every keyframe's texture refined, nothing skipped.
    assert_eq!(r["applied"].as_u64(), Some(queued), "{r}");
    assert_eq!((r["skipped"].as_u64(), r["failed"].as_u64()), (Some(0), Some(0)), "{r}");
    assert!(r["compute_ms"]["p50"].as_f64().is_some_and(|v| v > 0.0), "{r}");
    // Chunks were emitted again with the refined textures.
    let (emitted, chunks) = (map["chunks_emitted"].as_u64().unwrap_or(0), map["chunks"].as_u64().unwrap_or(0));
    assert!(chunks >= 1 && emitted > chunks, "{map}");
    assert!(stdout.contains("textures refined of"), "{stdout}");
    assert!(std::fs::metadata(&mesh).is_ok_and(|m| m.len() > 1000));
}

#[test]
fn run_serves_openigtlink_and_refuses_it_beyond_loopback_without_consent() {
    use endo_igtl::codec::{self, Header, Status};
    use std::io::Read;
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = small_config(tmp.path(), "");
    let stats = tmp.path().join("stats.json");
    // Port 0: the server takes one the system picks and prints it, so no other test's listener
    // (zenoh binds port 0 too) can take it between choosing and binding.
    let mut child = bin()
        .args(["run", "--seconds", "4", "--igtl-listen", "127.0.0.1:0", "--config"])
        .arg(&cfg)
        .arg("--stats-json")
        .arg(&stats)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("runs");
    let (lines, stdout_reader) = forward_lines(child.stdout.take().expect("stdout"));
    let prefix = "OpenIGTLink: listening on ";
    let addr = loop {
        match lines.recv_timeout(Duration::from_secs(60)) {
            Ok(l) if l.starts_with(prefix) => {
                break l[prefix.len()..].split_whitespace().next().unwrap_or_default().to_string();
            }
            Ok(_) => {}
            Err(e) => {
                let out = child.wait_with_output().expect("ends");
                panic!("no listening line ({e}): {}", String::from_utf8_lossy(&out.stderr));
            }
        }
    };
    let addr: std::net::SocketAddr = addr.parse().unwrap_or_else(|e| panic!("{addr}: {e}"));
    assert!(addr.ip().is_loopback() && addr.port() != 0, "the chosen port is printed: {addr}");
    let mut stream = std::net::TcpStream::connect(addr).unwrap_or_else(|e| panic!("{addr}: {e}"));
    stream.set_read_timeout(Some(Duration::from_secs(20))).expect("timeout");
    let (mut transforms, mut last_status) = (0, None);
    loop {
        let mut head = [0u8; codec::HEADER_SIZE];
        if stream.read_exact(&mut head).is_err() {
            break;
        }
        let h = Header::parse(&head).expect("a header");
        let mut body = vec![0u8; h.body_size as usize];
        stream.read_exact(&mut body).expect("the body");
        h.check_body(&body).expect("its CRC");
        match h.type_name.as_str() {
            "TRANSFORM" => transforms += 1,
            "STATUS" => last_status = Some(Status::decode(&body).expect("status")),
            _ => {}
        }
    }
    let out = child.wait_with_output().expect("ends");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = stdout_reader.join().expect("stdout reader");
    assert!(stdout.contains(&format!("igtl {addr}: ")), "the report names the address: {stdout}");
    assert!(transforms >= 30, "poses at the frame rate: {transforms}");
    let last = last_status.expect("status messages");
    assert_eq!(last.code, codec::status_code::SHUTTING_DOWN, "{last:?}");
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    assert!(json["igtl"]["accepted"].as_u64().is_some_and(|n| n >= 1), "{}", json["igtl"]);

    let out = bin()
        .args(["run", "--frames", "1", "--igtl-listen", "0.0.0.0:0", "--config"])
        .arg(&cfg)
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("igtl.listen = 0.0.0.0:0") && err.contains("igtl.allow_plaintext = true"), "{err}");
}

#[test]
fn run_publishes_ros2_when_asked_and_refuses_what_cannot_work() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = small_config(tmp.path(), "");
    let stats = tmp.path().join("stats.json");
    let out = bin()
        .env("RUST_LOG", "info")
        .args(["run", "--frames", "20", "--lockstep", "--ros2-domain", "3", "--config"])
        .arg(&cfg)
        .arg("--stats-json")
        .arg(&stats)
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let log = String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("ROS 2 over rmw_zenoh: publishing /endo/pose, /tf"), "{log}");
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    let r2 = &json["publish"]["ros2"];
    assert_eq!((r2["node"].as_str(), r2["domain_id"].as_u64()), (Some("/endo/endo_edge"), Some(3)), "{r2}");
    // Nobody subscribes: every pose is counted as unrouted, none lost silently.
    assert!(r2["unrouted"].as_u64().is_some_and(|n| n >= 20), "{r2}");

    for (args, want) in [
        (&["--ros2-domain", "233"][..], "--ros2-domain 233: a ROS domain id is 0 to 232"),
        (&["--ros2-domain", "0", "--no-publish"][..], "it needs publishing"),
    ] {
        let out = bin().args(["run", "--frames", "1"]).args(args).arg("--config").arg(&cfg).output().expect("runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(want), "{args:?}: {err}");
    }
}

#[test]
fn run_serves_the_viewer_when_asked_and_refuses_what_would_expose_it() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = small_config(tmp.path(), "");
    let stats = tmp.path().join("stats.json");
    let mcap = tmp.path().join("run.mcap");
    let out = bin()
        .args(["run", "--frames", "20", "--lockstep", "--no-publish", "--viewer-listen", "127.0.0.1:0"])
        .args(["--foxglove-listen", "127.0.0.1:0", "--mcap"])
        .arg(&mcap)
        .arg("--config")
        .arg(&cfg)
        .arg("--stats-json")
        .arg(&stats)
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line =
        stdout.lines().find(|l| l.starts_with("viewer: open http://127.0.0.1:")).unwrap_or_else(|| panic!("{stdout}"));
    assert!(line.ends_with("/ in a browser") && !line.contains(":0/"), "the chosen port is printed: {line}");
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    let v = &json["viewer"];
    assert!(v["poses"].as_u64().is_some_and(|n| n == 20), "every frame's pose reached the viewer: {v}");
    assert_eq!(v["clients"], 0, "{v}");
    assert!(stdout.contains("Foxglove: ws://127.0.0.1:") && stdout.contains("recording to"), "{stdout}");
    let f = &json["foxglove"];
    assert!(f["transforms"].as_u64().is_some_and(|n| n >= 18), "{f}");
    assert!(std::fs::metadata(&mcap).is_ok_and(|m| m.len() > 1000), "the recording was written");
    let out = bin()
        .args(["run", "--frames", "1", "--no-publish", "--mcap"])
        .arg(&mcap)
        .arg("--config")
        .arg(&cfg)
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("foxglove.mcap = ") && err.contains("exists"), "{err}");

    let cert = tmp.path().join("missing.pem");
    let key = tmp.path().join("key.pem");
    let tls = tmp.path().join("tls.toml");
    std::fs::write(
        &tls,
        std::fs::read_to_string(&cfg).expect("config")
            + &format!(
                "\n[viewer]\ntls_cert = {:?}\ntls_key = {:?}\n",
                cert.display().to_string(),
                key.display().to_string()
            ),
    )
    .expect("write");
    for (file, args, want) in [
        (&cfg, &["--viewer-listen", "0.0.0.0:0"][..], "viewer.listen = 0.0.0.0:0: beyond loopback without TLS"),
        (&cfg, &["--viewer-listen", "nowhere"][..], "viewer.listen"),
        (&tls, &["--viewer"][..], "viewer.tls_cert = "),
    ] {
        let out = bin()
            .args(["run", "--frames", "1", "--no-publish"])
            .args(args)
            .arg("--config")
            .arg(file)
            .output()
            .expect("runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(want), "{args:?}: {err}");
    }
}

/// `hil-sim` in its own process feeding `run` over a Unix socket: in lockstep the appliance
/// builds exactly the map it builds with the simulator in-process; real time works too; a
/// producer that is absent, wrong or broken stops the run with the socket named.
#[test]
fn hil_sim_feeds_the_appliance_from_its_own_process() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let socket = tmp.path().join("sim.sock");
    let base = small_config(tmp.path(), "");
    let text = std::fs::read_to_string(&base).expect("config");
    let in_process = tmp.path().join("in-process.toml");
    std::fs::write(&in_process, &text).expect("write");
    let streamed = tmp.path().join("streamed.toml");
    let streamed_text = format!(
        "{}[stream]\nsocket = {:?}\nconnect_timeout_s = 20.0\n",
        text.replacen("[source]\n", "[source]\nkind = \"stream\"\n", 1),
        socket.display().to_string()
    );
    std::fs::write(&streamed, streamed_text).expect("write");
    let producer = bin()
        .args(["hil-sim", "--lockstep", "--frames", "60", "--config"])
        .arg(&in_process)
        .arg("--socket")
        .arg(&socket)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("hil-sim starts");
    let run = |cfg: &Path, tag: &str, extra: &[&str]| {
        let (stats, mesh) = (tmp.path().join(format!("{tag}.json")), tmp.path().join(format!("{tag}.ply")));
        let out = bin()
            .args(["run", "--lockstep", "--no-publish", "--config"])
            .arg(cfg)
            .args(extra)
            .arg("--stats-json")
            .arg(&stats)
            .arg("--mesh-out")
            .arg(&mesh)
            .output()
            .expect("run");
        assert!(out.status.success(), "{tag}: {}", String::from_utf8_lossy(&out.stderr));
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
        (s, std::fs::read(&mesh).expect("mesh"))
    };
    let (s_stream, mesh_stream) = run(&streamed, "streamed", &[]);
    let p = producer.wait_with_output().expect("hil-sim ends");
    let said = String::from_utf8_lossy(&p.stdout);
    assert!(
        p.status.success() && said.contains("sent 60 frames to 1 reader(s)"),
        "{said}{}",
        String::from_utf8_lossy(&p.stderr)
    );
    assert!(!socket.exists(), "the producer removes its socket");
    let (s_sim, mesh_sim) = run(&in_process, "in-process", &["--frames", "60"]);
    assert_eq!(s_stream["completed"], 60);
    assert_eq!(s_stream["source"]["name"], "stream:hil-sim:slow-survey");
    assert_eq!(s_stream["tracking"], s_sim["tracking"], "same frames, same tracking");
    assert!(s_stream["map"]["chunks"].as_u64().unwrap_or(0) > 0, "{}", s_stream["map"]);
    assert!(mesh_stream == mesh_sim, "the streamed run's mesh is the in-process run's, byte for byte");

    // Real time: the producer paces at source.fps and stamps capture times that the appliance
    // takes as its own (latency since capture is then positive and plausible).
    let producer = bin()
        .args(["hil-sim", "--seconds", "6", "--config"])
        .arg(&in_process)
        .arg("--socket")
        .arg(&socket)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("hil-sim starts");
    let stats = tmp.path().join("rt.json");
    let out = bin()
        .args(["run", "--no-publish", "--seconds", "3", "--config"])
        .arg(&streamed)
        .arg("--stats-json")
        .arg(&stats)
        .output()
        .expect("run");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let p = producer.wait_with_output().expect("hil-sim ends");
    assert!(p.status.success(), "{}", String::from_utf8_lossy(&p.stderr));
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    assert!(s["completed"].as_u64().unwrap_or(0) >= 30, "{s}");
    let cap = &s["stages"][0]["since_capture_us"];
    assert!(cap["p50"].as_u64().is_some_and(|v| v > 0 && v < 2_000_000), "{cap}");

    // No producer: the run waits connect_timeout_s, then names the socket.
    let absent = tmp.path().join("absent.toml");
    std::fs::write(
        &absent,
        std::fs::read_to_string(&streamed).expect("cfg").replace("connect_timeout_s = 20.0", "connect_timeout_s = 0.2"),
    )
    .expect("write");
    let out = bin().args(["run", "--no-publish", "--seconds", "1", "--config"]).arg(&absent).output().expect("run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains(&format!("stream {}", socket.display()))
            && err.contains("cannot connect"),
        "{err}"
    );

    // Something that is not a producer on the socket, and one of the wrong frame size.
    for (bytes, says) in [
        (b"GET / HTTP/1.1\r\nHost: x\r\n\r\n........".to_vec(), "not a valid frame stream"),
        (header_bytes(320, 240), "320×240"),
    ] {
        let _ = std::fs::remove_file(&socket);
        let listener = std::os::unix::net::UnixListener::bind(&socket).expect("bind");
        let feeder = std::thread::spawn(move || {
            if let Ok((mut c, _)) = listener.accept() {
                let _ = std::io::Write::write_all(&mut c, &bytes);
                std::thread::sleep(Duration::from_millis(300));
            }
        });
        let out = bin().args(["run", "--no-publish", "--seconds", "2", "--config"]).arg(&absent).output().expect("run");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(says) && err.contains("stream "), "{says}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        feeder.join().expect("feeder");
    }
    // A producer that dies inside a frame: the run stops with the truncation named.
    let _ = std::fs::remove_file(&socket);
    let listener = std::os::unix::net::UnixListener::bind(&socket).expect("bind");
    let feeder = std::thread::spawn(move || {
        if let Ok((mut c, _)) = listener.accept() {
            let mut b = header_bytes(160, 120);
            b.extend_from_slice(b"FRM1");
            b.extend_from_slice(&[0u8; 50]);
            let _ = std::io::Write::write_all(&mut c, &b);
        }
    });
    let out = bin().args(["run", "--no-publish", "--seconds", "2", "--config"]).arg(&absent).output().expect("run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("ended inside a frame"), "{err}");
    feeder.join().expect("feeder");

    // hil-sim refuses a path that is some other file.
    let file = tmp.path().join("not-a-socket");
    std::fs::write(&file, b"x").expect("write");
    let out = bin().args(["hil-sim", "--frames", "1", "--socket"]).arg(&file).output().expect("hil-sim");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("exists and is not a socket"), "{err}");
    assert_eq!(std::fs::read(&file).expect("kept"), b"x", "the file is left alone");
}

/// A frame stream header announcing `w × h` frames with ground truth.
fn header_bytes(w: u32, h: u32) -> Vec<u8> {
    let mut b = b"ENDOFS01".to_vec();
    b.extend_from_slice(&w.to_le_bytes());
    b.extend_from_slice(&h.to_le_bytes());
    b.extend_from_slice(&30.0f64.to_le_bytes());
    b.extend_from_slice(&1u32.to_le_bytes());
    b.extend_from_slice(&4u16.to_le_bytes());
    b.extend_from_slice(b"test");
    b
}

/// The real phantom frames beside the repository (`../shared/data`).
fn phantom_dir() -> PathBuf {
    repo_root().join("../shared/data/phantom-bowel-320x240")
}

#[test]
fn depth_writes_one_map_per_frame_and_names_a_missing_or_corrupt_model() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let out_dir = tmp.path().join("depth");
    let mut frames: Vec<String> = std::fs::read_dir(phantom_dir())
        .expect("phantom")
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.ends_with(".png"))
        .collect();
    frames.sort();
    assert_eq!(frames.len(), 50);
    // config/replay-real.toml's depth (the light's fall-off), then the shipped network by name.
    let network = "models/depth/depth-sim-half16-160x120.onnx";
    for (model, says) in [(None, "the light's fall-off"), (Some(network), network)] {
        let _ = std::fs::remove_dir_all(&out_dir);
        let mut cmd = bin();
        cmd.args(["depth", "--images"]).arg(phantom_dir()).arg("--out").arg(&out_dir);
        if let Some(m) = model {
            cmd.args(["--model", m]);
        }
        let out = cmd.output().expect("runs");
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(stdout.contains("50 maps written") && stdout.contains(says), "{stdout}");
        let mut medians = Vec::new();
        for name in &frames {
            let img = image::open(out_dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
            let image::DynamicImage::ImageLuma16(d) = img else { panic!("{name}: not 16-bit grey") };
            assert_eq!(d.dimensions(), (320, 240), "{name}");
            // The phantom is lit to its edges (no scope border): the field of view is the frame.
            let mut valid: Vec<f64> = d.as_raw().iter().filter(|&&v| v > 0).map(|&v| f64::from(v) / 100.0).collect();
            assert!(valid.len() as f64 > 0.9 * 320.0 * 240.0, "{name}: {} pixels with depth", valid.len());
            assert!(valid.iter().all(|&mm| (1.0..=500.0).contains(&mm)), "{name}: depth outside depth.min_mm..max_mm");
            valid.sort_by(f64::total_cmp);
            medians.push(valid[valid.len() / 2]);
            // Depth, not a constant: the far and near tenths of the frame differ.
            let (near, far) = (valid[valid.len() / 10], valid[valid.len() * 9 / 10]);
            assert!(far > 1.1 * near, "{name}: depth from {near} to {far} mm");
        }
        if model.is_none() {
            // The shading's scale: the median brightness at depth.scale_mm (60 mm in the file).
            assert!(medians.iter().all(|m| (m - 60.0).abs() < 3.0), "{medians:?}");
        }
    }
    // A missing model and a corrupt one: exit 2, the file named, nothing written.
    let bad = tmp.path().join("corrupt.onnx");
    std::fs::write(&bad, b"not an onnx graph").expect("write");
    for model in [tmp.path().join("missing.onnx"), bad] {
        let dir = tmp.path().join("none");
        let out = bin()
            .args(["depth", "--images"])
            .arg(phantom_dir())
            .arg("--out")
            .arg(&dir)
            .arg("--model")
            .arg(&model)
            .output()
            .expect("runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains(&model.display().to_string()) && !err.contains("panicked"), "{err}");
        assert!(!dir.exists(), "nothing written for {}", model.display());
    }
    // The frames' own folder as --out would replace them: refused.
    let out =
        bin().args(["depth", "--images"]).arg(phantom_dir()).arg("--out").arg(phantom_dir()).output().expect("runs");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("would replace the frames"));
}

#[test]
fn a_range_network_gives_z_depth_through_the_lens() {
    // config/replay-phantom.toml runs the network trained on real video, whose output is the
    // range along each ray (`depth.output = "range"`), through a 70-degree pinhole. The same
    // network read as z-depth must differ from it by the cosine of each ray's angle to the axis.
    let tmp = tempfile::tempdir().expect("tempdir");
    let text = std::fs::read_to_string(repo_root().join("config/replay-phantom.toml")).expect("config");
    assert!(text.contains("\noutput = \"range\""), "config/replay-phantom.toml reads its network as range");
    let as_depth = tmp.path().join("as-depth.toml");
    std::fs::write(&as_depth, text.replace("\noutput = \"range\"", "\noutput = \"depth\"")).expect("write");
    let maps = |config: &Path, dir: &str| {
        let out_dir = tmp.path().join(dir);
        let out = bin()
            .args(["depth", "--images"])
            .arg(phantom_dir())
            .arg("--out")
            .arg(&out_dir)
            .arg("--config")
            .arg(config)
            .output()
            .expect("runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        let img = image::open(out_dir.join("frame_0200.png")).expect("a map");
        let image::DynamicImage::ImageLuma16(d) = img else { panic!("not 16-bit grey") };
        (d, stdout)
    };
    let (range, says) = maps(Path::new("config/replay-phantom.toml"), "range");
    assert!(says.contains("ranges made z-depth through the lens of [camera]"), "{says}");
    let (depth, _) = maps(&as_depth, "depth");
    // Median ratio over a 9 x 9 patch about (u, v), against the cosine at its centre.
    let ratio = |u: u32, v: u32| {
        let mut r: Vec<f64> = (v - 4..=v + 4)
            .flat_map(|y| (u - 4..=u + 4).map(move |x| (x, y)))
            .filter_map(|(x, y)| {
                let (a, b) = (range.get_pixel(x, y).0[0], depth.get_pixel(x, y).0[0]);
                (a > 0 && b > 0).then(|| f64::from(a) / f64::from(b))
            })
            .collect();
        assert!(r.len() > 40, "depth about ({u}, {v})");
        r.sort_by(f64::total_cmp);
        r[r.len() / 2]
    };
    let cos = |u: u32, v: u32| {
        let (x, y) = ((f64::from(u) - 159.5) / 228.5, (f64::from(v) - 119.5) / 228.5);
        1.0 / (1.0 + x * x + y * y).sqrt()
    };
    for (u, v) in [(160, 120), (20, 120), (160, 12), (20, 12), (300, 228)] {
        let (got, want) = (ratio(u, v), cos(u, v));
        assert!((got - want).abs() < 0.02, "at ({u}, {v}): range / depth {got:.3}, cosine {want:.3}");
    }
}

#[test]
fn replay_real_tracks_maps_publishes_and_writes_poses_on_real_frames() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let (mesh, poses, stats) = (tmp.path().join("map.glb"), tmp.path().join("poses.txt"), tmp.path().join("s.json"));
    let out = bin()
        .args(["run", "--config", "config/replay-real.toml", "--lockstep", "--zenoh-listen", "tcp/127.0.0.1:0"])
        .arg("--mesh-out")
        .arg(&mesh)
        .arg("--poses-out")
        .arg(&poses)
        .arg("--stats-json")
        .arg(&stats)
        .output()
        .expect("runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("tracking: track "), "{stdout}");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    let t = &s["tracking"];
    let (frames, tracked) = (s["completed"].as_u64().expect("completed"), t["tracked"].as_u64().expect("tracked"));
    assert_eq!(frames, 50, "{t}");
    assert!(tracked as f64 >= 0.9 * frames as f64, "{t}");
    assert!(s["publish"]["mesh_updates"].as_u64().is_some_and(|n| n > 0), "{}", s["publish"]);
    // One line per frame, in order, named by file; a pose on each tracked one.
    let text = std::fs::read_to_string(&poses).expect("poses");
    let lines: Vec<&str> =
        text.lines().filter(|l| !l.starts_with("# endo-edge") && !l.starts_with("# frame =")).collect();
    assert_eq!(lines.len(), 50, "{text}");
    for (k, line) in lines.iter().enumerate() {
        let name = format!("frame_{:04}.png", 200 + k);
        let cols: Vec<&str> = line.trim_start_matches("# ").split_whitespace().collect();
        assert_eq!(cols[0], name, "{line}");
        if !line.starts_with('#') {
            let v: Vec<f64> = cols[1..].iter().map(|c| c.parse().expect("number")).collect();
            assert_eq!(v.len(), 7, "{line}");
            let qn = (v[3] * v[3] + v[4] * v[4] + v[5] * v[5] + v[6] * v[6]).sqrt();
            assert!((qn - 1.0).abs() < 1e-6 && v.iter().all(|x| x.is_finite()), "{line}");
        }
    }
    assert_eq!(lines.iter().filter(|l| !l.starts_with('#')).count() as u64, tracked);
    let g = gltf::Gltf::open(&mesh).expect("mesh is a valid GLB");
    let blob = g.blob.as_deref().expect("GLB binary chunk");
    let vertices: usize = g
        .meshes()
        .flat_map(|m| m.primitives().collect::<Vec<_>>())
        .filter_map(|p| p.reader(|_| Some(blob)).read_positions().map(|it| it.count()))
        .sum();
    assert!(vertices > 1000, "{vertices} vertices");
    // A disk that refuses the poses: the run completes, the mesh is written, exit 1 naming it.
    if Path::new("/dev/full").exists() {
        std::fs::remove_file(&mesh).expect("remove");
        let out = bin()
            .args([
                "run",
                "--config",
                "config/replay-real.toml",
                "--lockstep",
                "--no-publish",
                "--poses-out",
                "/dev/full",
            ])
            .arg("--mesh-out")
            .arg(&mesh)
            .output()
            .expect("runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{err}");
        assert!(err.contains("--poses-out /dev/full: cannot write") && !err.contains("panicked"), "{err}");
        assert!(mesh.is_file(), "the mesh is still written");
    }
    // Poses need the tracker.
    let cfg = small_config(tmp.path(), "[odometry]\nenabled = false\n[map]\nenabled = false\n");
    let out = bin()
        .args(["run", "--no-publish", "--frames", "3", "--config"])
        .arg(&cfg)
        .arg("--poses-out")
        .arg(&poses)
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--poses-out needs the tracker"));
}

#[test]
fn photo_eval_finds_true_geometry_better_than_none_and_a_constant_depth() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cfg = small_config(tmp.path(), "");
    let seq = tmp.path().join("seq");
    let out = bin()
        .args(["sim-export", "--seconds", "2", "--hr", "none", "--profile", "fast-pan", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&seq)
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // The simulator's true poses, named by frame file (the TUM list has times in its first column).
    let gt = std::fs::read_to_string(seq.join("groundtruth.txt")).expect("groundtruth");
    let named: String = gt
        .lines()
        .filter(|l| !l.starts_with('#'))
        .enumerate()
        .map(|(k, l)| format!("{k:06}.png {}\n", l.split_whitespace().skip(1).collect::<Vec<_>>().join(" ")))
        .collect();
    let poses = tmp.path().join("gt.txt");
    std::fs::write(&poses, named).expect("write");
    // The simulator's lens is the 70-degree pinhole of config/replay-real.toml's `fov`.
    let run = |extra: &[&str]| {
        bin()
            .args(["photo-eval", "--gap", "5", "--depth-unit-mm", "0.1", "--pose-unit-mm", "1", "--json"])
            .args(extra)
            .arg("--images")
            .arg(seq.join("rgb"))
            .arg("--depth")
            .arg(seq.join("depth"))
            .arg("--poses")
            .arg(&poses)
            .output()
            .expect("runs")
    };
    let photo_eval = |extra: &[&str]| -> serde_json::Value {
        let out = run(extra);
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_str(stdout.lines().last().expect("json")).expect("json")
    };
    let beats = |v: &serde_json::Value, figures: &[&str]| {
        for figure in figures {
            let e = &v[figure];
            let (none, constant, depth) = (e["unwarped"].as_f64(), e["constant"].as_f64(), e["depth"].as_f64());
            let (none, constant, depth) = (none.expect("unwarped"), constant.expect("constant"), depth.expect("depth"));
            assert!(depth < 0.95 * none && depth < 0.95 * constant, "{figure}: {v}");
        }
    };
    // Fast panning over the deformable wall, lit from the moving tip: on every figure the true
    // geometry beats no warp and the constant depth of the same pixels. 160 x 120 frames are
    // analysed as they are.
    let v = photo_eval(&[]);
    assert_eq!(v["pairs"].as_u64(), Some(55), "{v}");
    assert_eq!(v["analysed"]["width"].as_u64(), Some(160), "{v}");
    beats(&v, &["rgb", "texture", "textured"]);
    // Analysed at half the size (frames, depth maps and lens scaled together), the true geometry
    // still wins on the texture.
    let half = photo_eval(&["--width", "80"]);
    assert_eq!((half["analysed"]["width"].as_u64(), half["analysed"]["height"].as_u64()), (Some(80), Some(60)));
    assert!(half["pixels"].as_u64() < v["pixels"].as_u64().map(|n| n / 3), "{half}");
    beats(&half, &["texture", "textured"]);
    // A pose file that names a frame not in the folder, and a malformed line: named.
    for (text, named) in [
        ("999999.png 0 0 0 0 0 0 1\n", "`999999.png` is not in --images"),
        ("000000.png 0 0 zero 0 0 0 1\n", "gt.txt line 1"),
    ] {
        std::fs::write(&poses, text).expect("write");
        let out = run(&[]);
        assert_eq!(out.status.code(), Some(2), "{text}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(named), "{text}: {err}");
    }
}
