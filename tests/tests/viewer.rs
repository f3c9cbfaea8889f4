//! The built-in viewer, looked at as a person would: headless Chromium (Debian's `chromium`,
//! driven by puppeteer-core from npm; `scripts/setup.sh` installs both) opens the page while a
//! lockstep run builds the map, and again after the appliance has stopped; the screenshots are
//! decoded here, not taken on the page's word. A WebSocket client written against the protocol
//! (`docs/viewer.md`) checks late joining, removal, refusals and the frozen-client case.

use endo_viewer::{Viewer, ViewerOptions};
use futures_util::StreamExt;
use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;
use tokio_tungstenite::tungstenite::Message;

fn config() -> config::Config {
    let mut cfg = tests::small_sim_config(320, 240);
    cfg.pipeline.lockstep = true;
    cfg
}

fn start(cfg: &config::Config, max_clients: usize) -> Viewer {
    let mut opts = ViewerOptions::from_config(cfg, 4 * 640 * 480 * 3);
    opts.listen = "127.0.0.1:0".into();
    opts.max_clients = max_clients;
    opts.client_timeout = Duration::from_secs(2);
    Viewer::start(opts).expect("the viewer starts on a free loopback port")
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

/// Pixels of the 3D view that are not the background (the panels were hidden for this shot).
fn coverage(png: &Path) -> f64 {
    let img = image::open(png).unwrap_or_else(|e| panic!("{}: {e}", png.display())).to_rgb8();
    let bg = [13i32, 17, 23];
    let covered =
        img.pixels().filter(|p| (0..3).map(|c| (i32::from(p.0[c]) - bg[c]).abs()).max().unwrap_or(0) > 24).count();
    covered as f64 / (img.width() * img.height()) as f64
}

#[test]
fn chromium_shows_the_map_while_it_grows_and_keeps_it_after_the_run() {
    let chromium = std::env::var_os("CHROMIUM").map_or_else(|| PathBuf::from("/usr/bin/chromium"), PathBuf::from);
    assert!(chromium.exists(), "{}: missing; ./scripts/setup.sh installs Debian's chromium", chromium.display());
    let script = root().join("browser/viewer.mjs");
    assert!(
        root().join("browser/node_modules/puppeteer-core").exists(),
        "tests/browser/node_modules: missing; ./scripts/setup.sh installs the npm packages (tests/browser/package-lock.json)"
    );
    let out = root().join("../target/viewer-screenshots");
    let _ = std::fs::remove_dir_all(&out);
    let cfg = config();
    let viewer = start(&cfg, 8);
    let node = Command::new("node")
        .arg(&script)
        .args(["--url", viewer.url(), "--chunks", "3", "--until-closed", "--out"])
        .arg(&out)
        .env("CHROMIUM", &chromium)
        .stdout(Stdio::piped())
        .spawn()
        .expect("node runs (./scripts/setup.sh installs nodejs)");
    assert!(tests::wait_for(Duration::from_secs(90), || viewer.report().clients >= 1), "the page connects");
    let map = tests::run_with_sinks(&cfg, viewer.chunk_sink(), viewer.frame_sink(), 240);
    let report = viewer.finish(Duration::from_secs(5));
    let result = node.wait_with_output().expect("the browser script ends");
    let stdout = String::from_utf8_lossy(&result.stdout);
    assert!(result.status.success(), "the browser script failed: {stdout}");
    let v: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap_or("")).expect("its JSON");

    // Errors the page logged, but for its reconnect attempts after the appliance stopped.
    let errors: Vec<&str> = v["errors"]
        .as_array()
        .expect("errors")
        .iter()
        .filter_map(|e| e.as_str())
        .filter(|e| !e.contains("ERR_CONNECTION_REFUSED"))
        .collect();
    assert!(errors.is_empty(), "the page logged errors: {errors:?}");
    let live = coverage(&out.join("viewer-live-canvas.png"));
    let after = coverage(&out.join("viewer-after-canvas.png"));
    assert!(live > 0.02, "the mesh covers {:.1}% of the view during the run", live * 100.0);
    assert!(after > 0.05, "the mesh covers {:.1}% of the view after the run", after * 100.0);

    let live_chunks = v["live"]["chunks"].as_u64().expect("live chunks");
    assert!(live_chunks >= 3, "{live_chunks} chunks on the page during the run");
    let map_ids: BTreeSet<String> =
        map.chunks.iter().filter(|(_, e)| !e.mesh.indices.is_empty()).map(|(id, _)| id.to_string()).collect();
    let page_ids: BTreeSet<String> = v["after"]["ids"]
        .as_array()
        .expect("ids after the run")
        .iter()
        .map(|s| s.as_str().expect("id").to_string())
        .collect();
    assert_eq!(page_ids, map_ids, "after the run the page shows exactly the map's chunks");
    assert_eq!(v["after"]["connected"], false, "the appliance closed the socket");
    assert_eq!(v["after"]["closeReason"], "appliance stopped");
    assert!(v["after"]["keyframes"].as_u64().unwrap_or(0) >= 1, "keyframe images reached the page");
    assert!(v["after"]["trajectory"].as_u64().unwrap_or(0) >= 100, "the trajectory is drawn: {}", v["after"]);
    assert_eq!(report.timed_out + report.send_errors, 0, "{report}");
    let lat: Vec<f64> = v["latencies_ms"].as_array().expect("latencies").iter().filter_map(|x| x.as_f64()).collect();
    assert!(!lat.is_empty(), "chunks that changed while the page watched were stamped");
    let arr: Vec<f64> = v["arrivals_ms"].as_array().expect("arrivals").iter().filter_map(|x| x.as_f64()).collect();
    // Every chunk version drawn while watching was stamped on arrival first (a version that a
    // newer one overtook during parsing is stamped on arrival only).
    assert!(arr.len() >= lat.len(), "arrivals {} < drawn {}", arr.len(), lat.len());
    assert!(v["after"]["renders"].as_u64().unwrap_or(0) >= 2, "the page redrew as the map changed: {}", v["after"]);
    println!(
        "viewer: coverage live {:.1}% / after {:.1}%; {} chunks; keyframe -> drawn {} samples; first mesh {} ms",
        live * 100.0,
        after * 100.0,
        page_ids.len(),
        lat.len(),
        v["live"]["firstMeshMs"]
    );
}

/// The messages a protocol client got: chunk id -> (version, GLB), and the text messages.
#[derive(Default)]
struct Seen {
    chunks: BTreeMap<String, (u64, Vec<u8>)>,
    removed: Vec<String>,
    hello: Option<serde_json::Value>,
    poses: usize,
    keyframes: usize,
    maps: usize,
}

impl Seen {
    fn take(&mut self, m: Message) {
        match m {
            Message::Text(t) => {
                let v: serde_json::Value = serde_json::from_str(&t).expect("text messages are JSON");
                match v["type"].as_str().expect("type") {
                    "hello" => self.hello = Some(v),
                    "map" => {
                        self.maps += 1;
                        let keep: BTreeSet<String> = v["chunks"]
                            .as_array()
                            .expect("ids")
                            .iter()
                            .map(|s| s.as_str().expect("id").into())
                            .collect();
                        self.chunks.retain(|id, _| keep.contains(id));
                    }
                    "poses" => self.poses += v["poses"].as_array().expect("poses").len(),
                    "remove" => {
                        let id = v["id"].as_str().expect("id").to_string();
                        assert!(self.chunks.remove(&id).is_some(), "removal of a chunk never sent: {id}");
                        self.removed.push(id);
                    }
                    "status" => assert!(v["status"].is_object()),
                    other => panic!("unknown message type {other}"),
                }
            }
            Message::Binary(b) => {
                let n = u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize;
                let h: serde_json::Value = serde_json::from_slice(&b[4..4 + n]).expect("header JSON");
                let payload = b[4 + n..].to_vec();
                match h["type"].as_str().expect("type") {
                    "chunk" => {
                        let id = h["id"].as_str().expect("id").to_string();
                        let version = h["version"].as_u64().expect("version");
                        if let Some((old, _)) = self.chunks.get(&id) {
                            assert!(version > *old, "{id}: version {version} after {old}");
                        }
                        self.chunks.insert(id, (version, payload));
                    }
                    "keyframe" => {
                        assert_eq!(&payload[..2], &[0xFF, 0xD8], "a JPEG");
                        self.keyframes += 1;
                    }
                    other => panic!("unknown binary type {other}"),
                }
            }
            _ => {}
        }
    }
}

fn ws_url(viewer: &Viewer) -> String {
    format!("ws://{}/ws", viewer.local_addr())
}

/// Reads until the socket closes or `quiet` passes without a message.
async fn read_all(url: &str, quiet: Duration) -> Seen {
    let (mut ws, _) = tokio_tungstenite::connect_async(url).await.expect("the page's socket opens");
    let mut seen = Seen::default();
    while let Ok(Some(Ok(m))) = tokio::time::timeout(quiet, ws.next()).await {
        if matches!(m, Message::Close(_)) {
            break;
        }
        seen.take(m);
    }
    seen
}

#[test]
fn a_late_page_gets_the_whole_map_and_a_frozen_one_holds_nothing_up() {
    let cfg = config();
    let viewer = start(&cfg, 3);
    let addr = viewer.local_addr();
    // A page that opens the socket and then never reads a byte.
    let mut frozen = std::net::TcpStream::connect(addr).expect("connects");
    write!(
        frozen,
        "GET /ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    .expect("upgrade request");
    assert!(tests::wait_for(Duration::from_secs(10), || viewer.report().clients == 1), "the frozen page is counted");
    let map = tests::run_with_sinks(&cfg, viewer.chunk_sink(), viewer.frame_sink(), 150);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    let url = ws_url(&viewer);
    // Joined after the whole run: it must get the map as it is now.
    let seen = rt.block_on(read_all(&url, Duration::from_millis(1500)));
    let hello = seen.hello.as_ref().expect("hello first");
    assert_eq!(hello["device"], cfg.device.name.as_str());
    assert!(hello["trajectory"].as_array().expect("trajectory").len() >= 100, "the path so far");
    let expect: BTreeMap<String, u64> = map
        .chunks
        .iter()
        .filter(|(_, e)| !e.mesh.indices.is_empty())
        .map(|(id, e)| (id.to_string(), u64::from(e.version)))
        .collect();
    let got: BTreeMap<String, u64> = seen.chunks.iter().map(|(id, (v, _))| (id.clone(), *v)).collect();
    assert!(!expect.is_empty());
    assert_eq!(got, expect, "the late page holds every chunk at its newest version");
    for (id, (_, glb)) in &seen.chunks {
        let g = gltf::Gltf::from_slice(glb).unwrap_or_else(|e| panic!("{id}: not GLB: {e}"));
        assert!(g.meshes().count() >= 1, "{id}: a mesh");
    }
    assert!(seen.keyframes >= 1, "the newest keyframe image");

    // Refusals: a page from another site, and one more than max_clients.
    let refused = |origin: Option<&str>| {
        let mut s = std::net::TcpStream::connect(addr).expect("connects");
        s.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
        let origin = origin.map(|o| format!("Origin: {o}\r\n")).unwrap_or_default();
        write!(
            s,
            "GET /ws HTTP/1.1\r\nHost: {addr}\r\n{origin}Upgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        .expect("request");
        let mut buf = [0u8; 64];
        let n = std::io::Read::read(&mut s, &mut buf).unwrap_or(0);
        (String::from_utf8_lossy(&buf[..n]).to_string(), s)
    };
    let (status, _) = refused(Some("http://evil.example"));
    assert!(status.starts_with("HTTP/1.1 403"), "another site's page is refused: {status}");
    let (a, _ka) = refused(None);
    let (b, _kb) = refused(None);
    assert!(a.starts_with("HTTP/1.1 101") && b.starts_with("HTTP/1.1 101"), "{a} / {b}");
    let (c, _) = refused(None);
    assert!(c.starts_with("HTTP/1.1 503"), "a fourth page beyond max_clients = 3: {c}");
    let r = viewer.report();
    assert_eq!((r.refused_origin, r.refused_full), (1, 1), "{r:?}");
    assert_eq!(r.chunks_held, expect.len());
    drop(frozen);
    let _ = viewer.finish(Duration::from_secs(1));
}

#[test]
fn pages_see_chunks_replaced_and_removed() {
    use endo_core::frame::Stamp;
    use endo_map::{ChunkId, ChunkUpdate, Mesh};
    let cfg = config();
    let viewer = start(&cfg, 4);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().expect("runtime");
    let url = ws_url(&viewer);
    let mut sink = viewer.chunk_sink();
    let tri = Mesh {
        positions: vec![[0.0, 0.0, 50.0], [10.0, 0.0, 50.0], [0.0, 10.0, 50.0]],
        normals: vec![[0.0, 0.0, -1.0]; 3],
        colours: vec![[200, 100, 100]; 3],
        indices: vec![0, 1, 2],
        texture: None,
    };
    let empty = Mesh::default();
    let stamp = Stamp::now();
    fn upd(id: i32, version: u32, stamp: Stamp, mesh: &Mesh) -> ChunkUpdate<'_> {
        ChunkUpdate { id: ChunkId([id, 0, 0]), version, keyframe_id: version, stamp, mesh }
    }
    let rt_handle = rt.handle().clone();
    let reader = rt_handle.spawn({
        let url = url.clone();
        async move { read_all(&url, Duration::from_millis(1500)).await }
    });
    assert!(tests::wait_for(Duration::from_secs(10), || viewer.report().clients == 1));
    for (n, (id, v, m)) in
        [(1, 1, &tri), (2, 1, &tri), (1, 2, &tri), (2, 2, &empty), (3, 1, &tri)].into_iter().enumerate()
    {
        sink(&upd(id, v, stamp, m));
        // Each version reaches the page before the next is handed over: a page that is behind
        // gets only the newest one (versions_skipped), and one that never got chunk 2 is sent no
        // removal of it, so without the wait a busy machine decides what this test sees.
        let delivered = || {
            let r = viewer.report();
            r.chunks_sent + r.removals_sent
        };
        assert!(
            tests::wait_for(Duration::from_secs(10), || delivered() > n as u64),
            "update {} of 5 reaches the page: {:?}",
            n + 1,
            viewer.report()
        );
    }
    let seen = rt.block_on(reader).expect("reader");
    let got: Vec<(String, u64)> = seen.chunks.iter().map(|(k, (v, _))| (k.clone(), *v)).collect();
    assert_eq!(got, vec![("1_0_0".to_string(), 2), ("3_0_0".to_string(), 1)]);
    assert_eq!(seen.removed, vec!["2_0_0".to_string()]);
    assert!(seen.maps == 1, "one map list, when it joined");
    // A page joining now gets only what is there.
    let late = rt.block_on(read_all(&url, Duration::from_millis(800)));
    assert_eq!(late.chunks.keys().cloned().collect::<Vec<_>>(), vec!["1_0_0".to_string(), "3_0_0".to_string()]);
    assert!(late.removed.is_empty());
    let _ = viewer.finish(Duration::from_secs(1));
}

#[test]
fn healthz_and_the_page_are_served_and_nothing_else() {
    let cfg = config();
    let viewer = start(&cfg, 2);
    let get = |path: &str| {
        let mut s = std::net::TcpStream::connect(viewer.local_addr()).expect("connects");
        s.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
        write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").expect("request");
        let mut body = String::new();
        let _ = std::io::Read::read_to_string(&mut s, &mut body);
        body
    };
    let page = get("/");
    assert!(page.starts_with("HTTP/1.1 200"), "{page}");
    assert!(page.contains("content-security-policy: default-src 'self'"), "{page}");
    assert!(page.contains("<script type=\"module\" src=\"/viewer.js\">"));
    let health = get("/healthz");
    assert!(health.starts_with("HTTP/1.1 200") && health.contains("\"state\":\"starting\""), "{health}");
    viewer.publish_status(&serde_json::json!({ "device": "tower-1", "fps": 30.0 }));
    let health = get("/healthz");
    assert!(health.contains("\"fps\":30.0") && health.contains("\"viewer\":{"), "{health}");
    for path in ["/vendor/three/build/three.module.js", "/vendor/three/loaders/GLTFLoader.js", "/viewer.js"] {
        let r = get(path);
        assert!(r.starts_with("HTTP/1.1 200") && r.contains("text/javascript"), "{path}: {}", &r[..80.min(r.len())]);
    }
    let missing = get("/../../etc/passwd");
    assert!(missing.starts_with("HTTP/1.1 404") || missing.starts_with("HTTP/1.1 400"), "{missing}");
    let _ = viewer.finish(Duration::from_secs(1));
}

#[test]
fn with_a_certificate_it_serves_https_and_nothing_in_plain_text() {
    use tokio_rustls::rustls;
    let tmp = tempfile::tempdir().expect("tempdir");
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).expect("certificate");
    let (cert, key) = (tmp.path().join("cert.pem"), tmp.path().join("key.pem"));
    std::fs::write(&cert, ck.cert.pem()).expect("cert");
    std::fs::write(&key, ck.signing_key.serialize_pem()).expect("key");
    let cfg = config();
    let mut opts = ViewerOptions::from_config(&cfg, 640 * 480 * 3);
    opts.listen = "127.0.0.1:0".into();
    opts.tls = Some((tmp.path().join("nope.pem"), key.clone()));
    let e = Viewer::start(opts.clone()).err().expect("a missing certificate is refused").to_string();
    assert!(e.starts_with("viewer.tls_cert = ") && e.contains("nope.pem"), "{e}");
    opts.tls = Some((key.clone(), key.clone()));
    let e = Viewer::start(opts.clone()).err().expect("a key is not a certificate").to_string();
    assert!(e.contains("viewer.tls_cert") && e.contains("no CERTIFICATE"), "{e}");
    opts.tls = Some((cert.clone(), key));
    let viewer = Viewer::start(opts).expect("starts with TLS");
    assert!(viewer.url().starts_with("https://"), "{}", viewer.url());

    let mut roots = rustls::RootCertStore::empty();
    roots.add(ck.cert.der().clone()).expect("root");
    #[allow(deprecated)]
    let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
    let client = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .expect("versions")
        .with_root_certificates(roots)
        .with_no_client_auth();
    let name = rustls::pki_types::ServerName::try_from("localhost").expect("name");
    let conn = rustls::ClientConnection::new(std::sync::Arc::new(client), name).expect("client");
    let sock = std::net::TcpStream::connect(viewer.local_addr()).expect("connects");
    sock.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
    let mut tls = rustls::StreamOwned::new(conn, sock);
    write!(tls, "GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").expect("request");
    let mut body = String::new();
    let _ = std::io::Read::read_to_string(&mut tls, &mut body);
    assert!(body.starts_with("HTTP/1.1 200") && body.contains("\"state\":\"starting\""), "{body}");

    let mut plain = std::net::TcpStream::connect(viewer.local_addr()).expect("connects");
    plain.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
    write!(plain, "GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n").expect("request");
    let mut buf = Vec::new();
    let _ = std::io::Read::read_to_end(&mut plain, &mut buf);
    assert!(!String::from_utf8_lossy(&buf).contains("starting"), "plain HTTP gets nothing");
    let _ = viewer.finish(Duration::from_secs(1));
}

#[test]
fn the_vendored_libraries_are_the_pinned_npm_package() {
    let out = Command::new(root().join("../scripts/vendor-viewer.sh")).arg("--check").output().expect("runs");
    assert!(
        out.status.success(),
        "firmware-app/viewer/web/vendor differs from the package in web/package-lock.json:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}
