//! The server on loopback with clients written against the codec: what a client that joins
//! late receives, newest versions, removals, requests, a frozen client, too many clients and a
//! client that sends garbage.

use endo_core::frame::{Frame, Stamp, TrackState};
use endo_igtl::codec::{self, Header, PolyData, Status};
use endo_igtl::{IgtlOptions, IgtlServer, chunk_device};
use endo_map::{ChunkId, ChunkUpdate, Mesh};
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

fn options() -> IgtlOptions {
    IgtlOptions {
        listen: "127.0.0.1:0".parse().expect("addr"),
        max_clients: 3,
        queue: 64,
        client_timeout: Duration::from_millis(600),
        images: true,
        image_distance_mm: 50.0,
        focal_px: Some(100.0),
    }
}

fn start() -> IgtlServer {
    IgtlServer::start(options(), 64 * 48 * 3).expect("starts")
}

/// A strip of `n` triangles, coloured.
fn mesh(n: usize, x0: f32) -> Mesh {
    let mut m = Mesh::default();
    for i in 0..=n + 1 {
        let x = x0 + i as f32;
        m.positions.push([x, (i % 2) as f32, 40.0]);
        m.normals.push([0.0, 0.0, -1.0]);
        m.colours.push([200, 100, (i * 10 % 256) as u8]);
    }
    for i in 0..n as u32 {
        m.indices.extend_from_slice(&[i, i + 1, i + 2]);
    }
    m
}

fn update(sink: &mut endo_map::ChunkSink, id: [i32; 3], version: u32, mesh: &Mesh) {
    sink(&ChunkUpdate { id: ChunkId(id), version, keyframe_id: version, stamp: Stamp::now(), mesh });
}

fn frame(x: f64, keyframe: bool) -> Frame {
    let mut f = Frame::with_capacity(64, 48, 1, false);
    f.pose.state = TrackState::Tracking;
    f.pose.world_from_camera = nalgebra::Isometry3::translation(x, 2.0, 3.0);
    f.pose.keyframe = keyframe;
    f.pre.set_size(64, 48).expect("fits");
    f.pre.as_bytes_mut().fill(77);
    f
}

/// A client that reads messages with the codec.
struct Client {
    stream: TcpStream,
}

impl Client {
    fn connect(server: &IgtlServer) -> Self {
        let stream = TcpStream::connect(server.local_addr()).expect("connects");
        stream.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
        Self { stream }
    }

    fn next(&mut self) -> Option<(Header, Vec<u8>)> {
        let mut head = [0u8; codec::HEADER_SIZE];
        self.stream.read_exact(&mut head).ok()?;
        let h = Header::parse(&head).expect("a valid header");
        let mut body = vec![0u8; h.body_size as usize];
        self.stream.read_exact(&mut body).ok()?;
        h.check_body(&body).expect("the CRC matches");
        Some((h, body))
    }

    /// Messages until `done` says so (or 5 s without one).
    fn until(&mut self, mut done: impl FnMut(&Header, &[u8]) -> bool) -> Vec<(Header, Vec<u8>)> {
        let mut got = Vec::new();
        while let Some((h, b)) = self.next() {
            let stop = done(&h, &b);
            got.push((h, b));
            if stop {
                break;
            }
        }
        got
    }

    fn send(&mut self, type_name: &str, device: &str) {
        let m = codec::message(type_name, device, 0, &[]).expect("request");
        self.stream.write_all(&m).expect("sends");
    }
}

fn models(msgs: &[(Header, Vec<u8>)]) -> BTreeMap<String, PolyData> {
    msgs.iter()
        .filter(|(h, _)| h.type_name == "POLYDATA")
        .map(|(h, b)| (h.device.clone(), PolyData::decode(b).expect("decodes")))
        .collect()
}

#[test]
fn a_late_joiner_gets_the_whole_map_then_the_newest_versions_and_removals() {
    let server = start();
    let mut chunks = server.chunk_sink();
    let mut frames = server.frame_sink();
    update(&mut chunks, [0, 0, 0], 1, &mesh(4, 0.0));
    update(&mut chunks, [1, 0, 0], 1, &mesh(6, 10.0));
    update(&mut chunks, [0, 0, 0], 2, &mesh(8, 0.0));
    frames(&frame(5.0, false));

    let mut c = Client::connect(&server);
    let mut n = 0;
    let got = c.until(|_, _| {
        n += 1;
        n == 3
    });
    let kinds: Vec<&str> = got.iter().map(|(h, _)| h.type_name.as_str()).collect();
    assert_eq!(kinds, ["TRANSFORM", "POLYDATA", "POLYDATA"], "the newest pose first, then the map");
    let m = decode_transform(&got[0]);
    assert_eq!((m[9], m[10], m[11]), (5.0, 2.0, 3.0), "translation in mm");
    assert_eq!((m[0], m[4], m[8]), (1.0, 1.0, 1.0), "identity rotation, column by column");
    let map = models(&got);
    assert_eq!(map[&chunk_device(ChunkId([0, 0, 0]))].polygons.len(), 8, "the newest version only");
    assert_eq!(map[&chunk_device(ChunkId([1, 0, 0]))].polygons.len(), 6);
    let colours = &map[&chunk_device(ChunkId([1, 0, 0]))].attributes[0];
    assert_eq!((colours.name.as_str(), colours.components, colours.data.len()), ("RGB", 3, 8 * 3));
    assert!(colours.data.iter().all(|v| (0.0..=1.0).contains(v)));

    // A new version, then a removal: both reach the connected client.
    update(&mut chunks, [1, 0, 0], 2, &mesh(2, 10.0));
    update(&mut chunks, [0, 0, 0], 3, &Mesh::default());
    let mut n = 0;
    let got = c.until(|h, _| {
        n += usize::from(h.type_name == "POLYDATA");
        n == 2
    });
    let map = models(&got);
    assert_eq!(map[&chunk_device(ChunkId([1, 0, 0]))].polygons.len(), 2);
    let removed = &map[&chunk_device(ChunkId([0, 0, 0]))];
    assert!(removed.points.is_empty() && removed.polygons.is_empty(), "a removed chunk is sent empty");

    // Requests: one chunk, the whole map, the status, something that does not exist.
    server.publish_status("tracking", &serde_json::json!({ "fps": 30.0 }));
    let _ = c.until(|h, _| h.type_name == "STATUS");
    c.send("GET_POLYDATA", &chunk_device(ChunkId([1, 0, 0])));
    let got = c.until(|h, _| h.type_name == "POLYDATA");
    assert_eq!(got.last().map(|(h, _)| h.device.clone()), Some(chunk_device(ChunkId([1, 0, 0]))));
    c.send("GET_STATUS", "");
    let got = c.until(|h, _| h.type_name == "STATUS");
    let s = Status::decode(&got.last().expect("status").1).expect("status");
    assert_eq!((s.code, s.error_name.as_str()), (codec::status_code::OK, "tracking"));
    assert!(s.message.contains("\"fps\":30.0"), "{}", s.message);
    c.send("GET_POLYDATA", "chunk_9_9_9");
    let got = c.until(|h, _| h.type_name == "STATUS");
    let s = Status::decode(&got.last().expect("status").1).expect("status");
    assert_eq!(s.code, codec::status_code::NOT_FOUND);
    c.send("GET_TRANS", "endo-camera");
    let got = c.until(|h, _| h.type_name == "TRANSFORM");
    assert_eq!(decode_transform(got.last().expect("transform"))[9], 5.0);

    // A keyframe's image, placed in front of the camera at the configured distance.
    frames(&frame(6.0, true));
    let got = c.until(|h, _| h.type_name == "IMAGE");
    let (h, px) = codec::ImageHeader::decode(&got.last().expect("image").1).expect("image");
    assert_eq!((h.size, h.components, px.len()), ([64, 48, 1], 3, 64 * 48 * 3));
    assert!((h.matrix[0][0] - 0.5).abs() < 1e-6, "50 mm / 100 px focal = 0.5 mm per pixel: {:?}", h.matrix);
    assert_eq!(h.matrix[3], [6.0, 2.0, 53.0], "the centre 50 mm along the camera's z");

    let report = server.finish(Duration::from_secs(1));
    assert_eq!(report.accepted, 1);
    assert_eq!(report.clients.iter().map(|c| c.crc_errors).sum::<u64>(), 0);
}

fn decode_transform(m: &(Header, Vec<u8>)) -> [f32; 12] {
    codec::decode_transform(&m.1).expect("transform")
}

#[test]
fn a_frozen_client_is_cut_off_and_never_slows_the_others() {
    let server = start();
    let mut chunks = server.chunk_sink();
    let mut frames = server.frame_sink();
    // Connects and never reads.
    let frozen = TcpStream::connect(server.local_addr()).expect("connects");
    let mut reader = Client::connect(&server);
    let t0 = Instant::now();
    while server.report().clients.len() < 2 && t0.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(10));
    }
    // Big chunks, many versions: the frozen client's socket buffers fill within a few.
    let big = mesh(20_000, 0.0);
    let mut longest = Duration::ZERO;
    let mut received = 0usize;
    for v in 1..=40u32 {
        let t = Instant::now();
        update(&mut chunks, [v as i32 % 4, 0, 0], v, &big);
        frames(&frame(v as f64, false));
        longest = longest.max(t.elapsed());
        received += reader.until(|h, _| h.type_name == "POLYDATA").len();
        std::thread::sleep(Duration::from_millis(30));
    }
    assert!(received >= 40, "the reading client got every version it was sent");
    let t0 = Instant::now();
    while server.report().timed_out == 0 && t0.elapsed() < Duration::from_secs(10) {
        frames(&frame(0.0, false));
        let _ = reader.until(|h, _| h.type_name == "TRANSFORM");
        std::thread::sleep(Duration::from_millis(20));
    }
    let r = server.report();
    assert_eq!(r.timed_out, 1, "the frozen client is disconnected: {r:?}");
    assert_eq!(r.clients.len(), 1, "the reading client stays: {r:?}");
    // The sinks return at once: they never write to a socket (a loose bound, far above the
    // microseconds they take, and far below the client timeout they would take if they waited).
    assert!(longest < Duration::from_millis(300), "a sink call took {longest:?}");
    drop(frozen);
    server.finish(Duration::from_millis(200));
}

#[test]
fn clients_beyond_the_limit_are_refused_and_garbage_closes_only_its_sender() {
    let server = start();
    let mut chunks = server.chunk_sink();
    update(&mut chunks, [0, 0, 0], 1, &mesh(3, 0.0));
    let mut ok: Vec<Client> = (0..3).map(|_| Client::connect(&server)).collect();
    for c in &mut ok {
        assert_eq!(c.next().map(|(h, _)| h.type_name), Some("POLYDATA".to_string()));
    }
    let mut extra = TcpStream::connect(server.local_addr()).expect("the kernel accepts");
    extra.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
    let mut buf = [0u8; 1];
    assert_eq!(extra.read(&mut buf).ok(), Some(0), "the fourth client is closed at once");
    assert_eq!(server.report().refused, 1);

    // Not OpenIGTLink: that client is closed, the others are not.
    ok[0].stream.write_all(&[0xff; 64]).expect("sends");
    // A request with a wrong CRC: counted and ignored; the connection stays.
    let mut bad = codec::message("GET_STATUS", "", 0, b"x").expect("message");
    let last = bad.len() - 1;
    bad[last] ^= 0xff;
    ok[1].stream.write_all(&bad).expect("sends");
    let t0 = Instant::now();
    while (server.report().clients.len() > 2 || server.report().clients.iter().all(|c| c.crc_errors == 0))
        && t0.elapsed() < Duration::from_secs(5)
    {
        std::thread::sleep(Duration::from_millis(10));
    }
    let r = server.report();
    assert_eq!(r.clients.len(), 2, "{r:?}");
    assert_eq!(r.clients.iter().map(|c| c.crc_errors).sum::<u64>(), 1, "{r:?}");
    update(&mut chunks, [0, 0, 0], 2, &mesh(5, 0.0));
    for c in &mut ok[1..] {
        let got = c.until(|h, _| h.type_name == "POLYDATA");
        assert_eq!(models(&got).values().next().map(|m| m.polygons.len()), Some(5));
    }
    server.finish(Duration::from_millis(200));
}

#[test]
fn a_plain_text_address_beyond_loopback_is_refused_unless_allowed() {
    let mut cfg = config::Config::default();
    cfg.igtl.listen = "0.0.0.0:18944".into();
    let e = IgtlOptions::from_config(&cfg).expect_err("refused").to_string();
    assert!(e.contains("igtl.listen = 0.0.0.0:18944") && e.contains("igtl.allow_plaintext = true"), "{e}");
    cfg.igtl.allow_plaintext = true;
    assert!(IgtlOptions::from_config(&cfg).is_ok());
    cfg.igtl.listen = "localhost".into();
    let e = IgtlOptions::from_config(&cfg).expect_err("no port").to_string();
    assert!(e.starts_with("igtl.listen = `localhost`"), "{e}");
    // A port someone else holds.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let mut o = options();
    o.listen = taken.local_addr().expect("addr");
    let e = IgtlServer::start(o, 0).err().expect("port taken").to_string();
    assert!(e.contains("cannot listen"), "{e}");
}

#[test]
fn finish_returns_at_once_with_a_frozen_client_whose_writes_block() {
    let mut o = options();
    o.client_timeout = Duration::from_secs(60);
    let server = IgtlServer::start(o, 0).expect("starts");
    let mut chunks = server.chunk_sink();
    let frozen = TcpStream::connect(server.local_addr()).expect("connects");
    let t0 = Instant::now();
    while server.report().clients.is_empty() && t0.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(10));
    }
    // Far more than the socket buffers hold: the writer blocks in a write.
    let big = mesh(50_000, 0.0);
    for v in 1..=30u32 {
        update(&mut chunks, [v as i32, 0, 0], v, &big);
    }
    std::thread::sleep(Duration::from_millis(300));
    let t = Instant::now();
    let report = server.finish(Duration::from_millis(100));
    // Without the shutdown from outside, the blocked write would hold the join for the 60 s
    // client timeout.
    assert!(t.elapsed() < Duration::from_secs(10), "finish took {:?}", t.elapsed());
    assert_eq!(report.timed_out, 0);
    drop(frozen);
}
