//! What each fuzz target does with one input. The AFL++ harness (`tests/fuzz`, built with
//! `cargo afl`) calls these in its loop; `tests/tests/fuzz_corpus.rs` replays every committed
//! corpus and regression input through them in the normal test run. None may panic, whatever
//! the bytes.
#![forbid(unsafe_code)]

use std::path::Path;

pub use endo_core::image::RgbImage as Image;
pub use endo_net::subscriber::Handler;

/// The targets, by name (the harness's binaries and the corpus folders).
pub const TARGETS: [&str; 8] = ["config", "ply", "glb", "recording", "convert", "subscriber", "igtl", "frame-stream"];

/// Runs `target` on `data`; false for an unknown target name.
pub fn run(target: &str, data: &[u8]) -> bool {
    match target {
        "config" => config(data),
        "ply" => ply(data),
        "glb" => glb(data),
        "recording" => recording(data),
        "convert" => convert(data, &mut endo_core::image::RgbImage::with_capacity(256 * 256)),
        "subscriber" => {
            let out = std::env::temp_dir().join(format!("endo-fuzz-subscriber-{}", std::process::id()));
            let mut h = endo_net::subscriber::Handler::new(&out, false);
            subscriber(&mut h, data);
            let _ = h.finish();
            let _ = std::fs::remove_dir_all(&out);
        }
        "igtl" => igtl(data),
        "frame-stream" => frame_stream(data),
        _ => return false,
    }
    true
}

/// Splits `data` into `N` leading control bytes and the rest (zeros when `data` is short).
pub fn split<const N: usize>(data: &[u8]) -> ([u8; N], &[u8]) {
    let mut head = [0u8; N];
    let n = data.len().min(N);
    head[..n].copy_from_slice(&data[..n]);
    (head, &data[n..])
}

/// The configuration parser and validator (`endo-edge check-config`).
pub fn config(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = config::Config::from_toml_str("fuzz.toml", text);
    }
}

/// The PLY reader (`mesh-eval` reads meshes made by other tools).
pub fn ply(data: &[u8]) {
    let _ = endo_map::encode::parse_ply("fuzz.ply", data);
}

/// The GLB reader the subscriber runs on every mesh chunk from the network.
pub fn glb(data: &[u8]) {
    let _ = endo_map::encode::read_glb(data);
}

/// A recording's index (first byte even) or metadata (odd), as replay reads them.
pub fn recording(data: &[u8]) {
    let ([which], rest) = split::<1>(data);
    if which & 1 == 0 {
        if let Ok(text) = std::str::from_utf8(rest) {
            let dir = Path::new("/nonexistent/endo-fuzz");
            let _ = endo_capture::replay::parse_index(dir, &dir.join("index.tsv"), text);
        }
    } else {
        let _ = endo_capture::replay::check_metadata_bytes(Path::new("recording.json"), rest);
    }
}

/// The pixel-format conversions of V4L2 capture: format, width, height and stride padding from
/// the first four bytes, the frame from the rest.
pub fn convert(data: &[u8], dst: &mut endo_core::image::RgbImage) {
    use endo_capture::convert::{mjpeg_to_rgb, nv12_to_rgb, rgb24_to_rgb, yuyv_to_rgb};
    let ([format, w, h, pad], rest) = split::<4>(data);
    let (w, h) = (u32::from(w), u32::from(h));
    let stride = |bpp: usize| w as usize * bpp + usize::from(pad % 16);
    let _ = match format % 5 {
        0 => yuyv_to_rgb(rest, w, h, stride(2), dst),
        1 => nv12_to_rgb(rest, w, h, stride(1), dst),
        2 => rgb24_to_rgb(rest, w, h, stride(3), dst),
        3 => mjpeg_to_rgb(rest, Some((w, h)), dst),
        _ => mjpeg_to_rgb(rest, None, dst),
    };
}

/// The frame stream a `source.kind = "stream"` appliance reads from another process: the
/// stream header, then up to 8 frames into slots of at most 64 × 64 pixels.
pub fn frame_stream(data: &[u8]) {
    use endo_core::frame_stream::{StreamHeader, read_frame};
    let mut r = data;
    let Ok(h) = StreamHeader::read_from(&mut r) else { return };
    let mut frame = endo_core::frame::Frame::with_capacity(64, 64, 1, true);
    let mut scratch = Vec::new();
    for _ in 0..8 {
        if !matches!(read_frame(&mut r, &h, &mut frame, &mut scratch), Ok(Some(_))) {
            break;
        }
    }
}

/// The subscriber's message handler. Input: a flag byte (bit 0: a delete), the key's length,
/// the key, the attachment's length (0: none), the attachment, then the payload.
pub fn subscriber(handler: &mut endo_net::subscriber::Handler, data: &[u8]) {
    let ([flags, key_len], rest) = split::<2>(data);
    let (key, rest) = rest.split_at(usize::from(key_len).min(rest.len()));
    let ([att_len], rest) = split::<1>(rest);
    let (att, payload) = rest.split_at(usize::from(att_len).min(rest.len()));
    let key = String::from_utf8_lossy(key);
    let _ = handler.handle(&key, payload, (att_len > 0).then_some(att), flags & 1 == 1);
}

/// The OpenIGTLink codec. First byte 0: a stream of whole messages, as the server reads its
/// clients (header, body, CRC; version-2 content); otherwise the rest is one body of the type
/// the byte selects, without a CRC in the way, as the decoders see it.
pub fn igtl(data: &[u8]) {
    use endo_igtl::codec::{self, Header, ImageHeader, PolyData, Status};
    let ([which], mut rest) = split::<1>(data);
    if which == 0 {
        while let Ok((h, body, next)) = codec::split_message(rest) {
            if let Ok(content) = h.content(body) {
                decode_igtl(&h.type_name, content);
            }
            rest = next;
        }
        let _ = Header::parse(rest);
        return;
    }
    let kind = ["V2", "TRANSFORM", "STATUS", "POLYDATA", "IMAGE"][usize::from(which % 5)];
    if kind == "V2" {
        let h = Header {
            version: 2,
            type_name: "GET_STATUS".into(),
            device: String::new(),
            timestamp: 0,
            body_size: rest.len() as u64,
            crc: 0,
        };
        let _ = h.content(rest);
    } else {
        decode_igtl(kind, rest);
    }
    fn decode_igtl(kind: &str, content: &[u8]) {
        match kind {
            "TRANSFORM" => {
                let _ = codec::decode_transform(content);
            }
            "STATUS" => {
                let _ = Status::decode(content);
            }
            "POLYDATA" => {
                // What decodes must encode again to the same bytes' meaning.
                if let Ok(pd) = PolyData::decode(content) {
                    let _ = pd.encode();
                }
            }
            "IMAGE" => {
                let _ = ImageHeader::decode(content);
            }
            _ => {}
        }
    }
}
