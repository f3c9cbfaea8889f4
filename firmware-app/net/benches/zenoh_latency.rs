//! Publish-to-receive latency of GLB mesh payloads over zenoh on loopback, against plain TCP
//! on loopback in the same run as the baseline.
//!
//! Two zenoh sessions in this process (a peer that listens on 127.0.0.1, a peer that connects
//! to it: the bytes cross the kernel's loopback TCP like between two processes) exchange real
//! GLBs written by the appliance's encoder, of about 100 KB, 1 MB and 5 MB, one at a time with
//! `CongestionControl::Block` as the publisher sends meshes. The same bytes then go over a bare
//! TCP socket, length-prefixed. Prints p50/p99 per size and the zenoh/TCP ratio of the medians.
//!
//! `cargo bench -p firmware-app --bench zenoh_latency` (`-- --quick` for fewer messages).

use endo_map::encode::{ChunkMeta, glb};
use endo_map::{ChunkId, Mesh};
use std::io::{Read, Write};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;

/// A GLB of about `bytes` bytes: a grid of vertices with two triangles per cell.
fn payload(bytes: usize) -> Vec<u8> {
    // Per vertex 12 (position) + 12 (normal) + 4 (colour) bytes, plus about 2 triangles of
    // 12 bytes each.
    let n = (bytes / 52).max(4);
    let side = (n as f64).sqrt() as usize;
    let mut m = Mesh::default();
    for y in 0..side {
        for x in 0..side {
            m.positions.push([x as f32 * 0.5, y as f32 * 0.5, 40.0 + ((x * y) % 7) as f32 * 0.1]);
            m.normals.push([0.0, 0.0, -1.0]);
            m.colours.push([(x % 256) as u8, (y % 256) as u8, 128]);
        }
    }
    for y in 0..side - 1 {
        for x in 0..side - 1 {
            let i = (y * side + x) as u32;
            let s = side as u32;
            m.indices.extend_from_slice(&[i, i + 1, i + s, i + 1, i + s + 1, i + s]);
        }
    }
    let meta = ChunkMeta { id: ChunkId([0, 0, 0]), version: 1, keyframe_id: 0, t_source_s: 0.0 };
    glb(&[(meta, &m)]).expect("encodes")
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn zenoh_round(rt: &tokio::runtime::Runtime, port: u16, payloads: &[(Vec<u8>, usize)]) -> Vec<Vec<f64>> {
    rt.block_on(async {
        let mut a = zenoh::Config::from_json5(
            r#"{ mode: "peer", listen: { endpoints: [] }, scouting: { multicast: { enabled: false } } }"#,
        )
        .expect("config");
        a.insert_json5("listen/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]")).expect("listen");
        let mut b = zenoh::Config::from_json5(
            r#"{ mode: "peer", listen: { endpoints: [] }, scouting: { multicast: { enabled: false } } }"#,
        )
        .expect("config");
        b.insert_json5("connect/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]")).expect("connect");
        let pub_s = zenoh::open(a).await.expect("publisher session");
        let sub_s = zenoh::open(b).await.expect("subscriber session");
        let (tx, rx) = std::sync::mpsc::channel::<(usize, Instant)>();
        let _sub = sub_s
            .declare_subscriber("bench/mesh/**")
            .callback(move |s| {
                let _ = tx.send((s.payload().len(), Instant::now()));
            })
            .await
            .expect("subscriber");
        let publisher = pub_s
            .declare_publisher("bench/mesh/0_0_0")
            .congestion_control(CongestionControl::Block)
            .await
            .expect("publisher");
        // Wait until the subscription has reached the publisher.
        let t0 = Instant::now();
        loop {
            publisher.put(vec![0u8; 8]).await.expect("put");
            if rx.recv_timeout(Duration::from_millis(100)).is_ok() || t0.elapsed() > Duration::from_secs(10) {
                break;
            }
        }
        while rx.try_recv().is_ok() {}
        let mut out = Vec::new();
        for (bytes, n) in payloads {
            let mut lat = Vec::with_capacity(*n);
            for i in 0..n + 5 {
                let t = Instant::now();
                publisher.put(bytes.clone()).await.expect("put");
                let (len, at) = rx.recv_timeout(Duration::from_secs(10)).expect("received within 10 s");
                assert_eq!(len, bytes.len());
                if i >= 5 {
                    lat.push(at.duration_since(t).as_secs_f64() * 1e3);
                }
            }
            out.push(lat);
        }
        let _ = sub_s.close().await;
        let _ = pub_s.close().await;
        out
    })
}

fn tcp_round(payloads: &[(Vec<u8>, usize)]) -> Vec<Vec<f64>> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = listener.local_addr().expect("addr");
    let total: usize = payloads.iter().map(|(_, n)| n + 5).sum();
    let reader = std::thread::spawn(move || {
        let (mut s, _) = listener.accept().expect("accept");
        let mut times = Vec::with_capacity(total);
        let mut buf = Vec::new();
        for _ in 0..total {
            let mut len = [0u8; 8];
            s.read_exact(&mut len).expect("length");
            buf.resize(u64::from_le_bytes(len) as usize, 0);
            s.read_exact(&mut buf).expect("payload");
            times.push(Instant::now());
            s.write_all(&[1]).expect("ack");
        }
        times
    });
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    s.set_nodelay(true).expect("nodelay");
    let mut sent = Vec::with_capacity(total);
    for (bytes, n) in payloads {
        for _ in 0..n + 5 {
            sent.push(Instant::now());
            s.write_all(&(bytes.len() as u64).to_le_bytes()).expect("length");
            s.write_all(bytes).expect("payload");
            let mut ack = [0u8; 1];
            s.read_exact(&mut ack).expect("ack");
        }
    }
    let got = reader.join().expect("reader");
    let mut out = Vec::new();
    let mut k = 0;
    for (_, n) in payloads {
        let lat: Vec<f64> =
            (0..n + 5).map(|i| got[k + i].duration_since(sent[k + i]).as_secs_f64() * 1e3).skip(5).collect();
        k += n + 5;
        out.push(lat);
    }
    out
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let scale = if quick { 4 } else { 1 };
    let payloads: Vec<(Vec<u8>, usize)> =
        [(100_000, 400), (1_000_000, 200), (5_000_000, 60)].iter().map(|&(b, n)| (payload(b), n / scale)).collect();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    let port = std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("port");
    let mut z = zenoh_round(&rt, port, &payloads);
    let mut t = tcp_round(&payloads);
    println!("zenoh publish-to-receive on loopback (CongestionControl::Block), GLB payloads, one at a time");
    println!(
        "{:>10} {:>6} {:>12} {:>12} {:>12} {:>12} {:>10}",
        "bytes", "n", "zenoh p50", "zenoh p99", "tcp p50", "tcp p99", "p50 ratio"
    );
    for (i, (bytes, n)) in payloads.iter().enumerate() {
        let (zp50, zp99) = (percentile(&mut z[i], 0.5), percentile(&mut z[i], 0.99));
        let (tp50, tp99) = (percentile(&mut t[i], 0.5), percentile(&mut t[i], 0.99));
        println!(
            "{:>10} {:>6} {:>9.3} ms {:>9.3} ms {:>9.3} ms {:>9.3} ms {:>9.2}x",
            bytes.len(),
            n,
            zp50,
            zp99,
            tp50,
            tp99,
            zp50 / tp50
        );
    }
}
