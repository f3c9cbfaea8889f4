//! Pixel-format conversions from what capture devices deliver to RGB8.
//!
//! YUV formats use the BT.601 limited-range integer transform that V4L2 devices and libv4lconvert
//! use (`Y` in 16..235, chroma in 16..240):
//!
//! ```text
//! C = Y - 16, D = U - 128, E = V - 128
//! R = clamp((298 C + 409 E + 128) >> 8)
//! G = clamp((298 C - 100 D - 208 E + 128) >> 8)
//! B = clamp((298 C + 516 D + 128) >> 8)
//! ```
//!
//! Every function checks the buffer sizes first and returns an error naming the format instead of
//! reading out of bounds; nothing here allocates except the JPEG decoder.

use endo_core::image::RgbImage;

/// Why a buffer could not be converted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{format} frame: {reason}")]
pub struct ConvertError {
    /// The source format.
    pub format: &'static str,
    /// What was wrong.
    pub reason: String,
}

fn err(format: &'static str, reason: impl Into<String>) -> ConvertError {
    ConvertError { format, reason: reason.into() }
}

#[inline]
fn clamp8(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}

/// One BT.601 limited-range YUV sample to RGB.
#[inline]
pub fn yuv_to_rgb(y: u8, u: u8, v: u8) -> [u8; 3] {
    let c = 298 * (i32::from(y) - 16);
    let d = i32::from(u) - 128;
    let e = i32::from(v) - 128;
    [clamp8((c + 409 * e + 128) >> 8), clamp8((c - 100 * d - 208 * e + 128) >> 8), clamp8((c + 516 * d + 128) >> 8)]
}

fn sized(dst: &mut RgbImage, width: u32, height: u32, format: &'static str) -> Result<(), ConvertError> {
    dst.set_size(width, height).map_err(|e| err(format, e.to_string()))
}

fn need(src: &[u8], expected: usize, width: u32, height: u32, format: &'static str) -> Result<(), ConvertError> {
    if src.len() < expected {
        return Err(err(format, format!("{} bytes, expected {expected} for {width}x{height}", src.len())));
    }
    Ok(())
}

/// Checks a packed format's buffer (`bytes_per_px` per pixel, rows `stride` apart) and sizes
/// `dst`; returns the row length in bytes and the effective stride.
fn packed(
    src: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    bytes_per_px: usize,
    format: &'static str,
    dst: &mut RgbImage,
) -> Result<(usize, usize), ConvertError> {
    let row = width as usize * bytes_per_px;
    let stride = stride.max(row);
    need(src, stride * (height as usize).saturating_sub(1) + row, width, height, format)?;
    sized(dst, width, height, format)?;
    Ok((row, stride))
}

/// Packed YUV 4:2:2 (`Y0 U Y1 V`), `stride` bytes per row (at least `2 × width`).
pub fn yuyv_to_rgb(src: &[u8], width: u32, height: u32, stride: usize, dst: &mut RgbImage) -> Result<(), ConvertError> {
    const F: &str = "YUYV";
    if !width.is_multiple_of(2) {
        return Err(err(F, format!("odd width {width}")));
    }
    let (row, stride) = packed(src, width, height, stride, 2, F, dst)?;
    let out = dst.as_bytes_mut();
    for y in 0..height as usize {
        let s = &src[y * stride..y * stride + row];
        let o = &mut out[y * width as usize * 3..(y + 1) * width as usize * 3];
        for (q, px) in s.chunks_exact(4).zip(o.chunks_exact_mut(6)) {
            let (y0, u, y1, v) = (q[0], q[1], q[2], q[3]);
            px[..3].copy_from_slice(&yuv_to_rgb(y0, u, v));
            px[3..].copy_from_slice(&yuv_to_rgb(y1, u, v));
        }
    }
    Ok(())
}

/// Planar Y (`stride` bytes per row) followed by interleaved `U V` at half resolution.
pub fn nv12_to_rgb(src: &[u8], width: u32, height: u32, stride: usize, dst: &mut RgbImage) -> Result<(), ConvertError> {
    const F: &str = "NV12";
    if width == 0 || height == 0 || !width.is_multiple_of(2) || !height.is_multiple_of(2) {
        return Err(err(F, format!("size {width}x{height} is not even and at least 2x2")));
    }
    let (w, h) = (width as usize, height as usize);
    let stride = stride.max(w);
    need(src, stride * h + stride * (h / 2 - 1) + w, width, height, F)?;
    sized(dst, width, height, F)?;
    let (luma, chroma) = src.split_at(stride * h);
    let out = dst.as_bytes_mut();
    for y in 0..h {
        let yrow = &luma[y * stride..y * stride + w];
        let crow = &chroma[(y / 2) * stride..(y / 2) * stride + w];
        let o = &mut out[y * w * 3..(y + 1) * w * 3];
        for ((ys, uv), px) in yrow.chunks_exact(2).zip(crow.chunks_exact(2)).zip(o.chunks_exact_mut(6)) {
            px[..3].copy_from_slice(&yuv_to_rgb(ys[0], uv[0], uv[1]));
            px[3..].copy_from_slice(&yuv_to_rgb(ys[1], uv[0], uv[1]));
        }
    }
    Ok(())
}

/// Packed 8-bit RGB, `stride` bytes per row.
pub fn rgb24_to_rgb(
    src: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    dst: &mut RgbImage,
) -> Result<(), ConvertError> {
    const F: &str = "RGB24";
    let (row, stride) = packed(src, width, height, stride, 3, F, dst)?;
    let out = dst.as_bytes_mut();
    for y in 0..height as usize {
        out[y * row..(y + 1) * row].copy_from_slice(&src[y * stride..y * stride + row]);
    }
    Ok(())
}

/// The Huffman tables of ITU-T T.81 Annex K.3 as one DHT segment: many UVC devices send
/// Motion-JPEG frames without tables and rely on these (the AVI MJPEG convention). Built once.
static STANDARD_DHT: std::sync::LazyLock<Vec<u8>> = std::sync::LazyLock::new(standard_dht);

fn standard_dht() -> Vec<u8> {
    const DC_LUMA_BITS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
    const DC_CHROMA_BITS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
    const DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
    const AC_LUMA_BITS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d];
    const AC_LUMA: [u8; 162] = [
        0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07, 0x22, 0x71,
        0x14, 0x32, 0x81, 0x91, 0xa1, 0x08, 0x23, 0x42, 0xb1, 0xc1, 0x15, 0x52, 0xd1, 0xf0, 0x24, 0x33, 0x62, 0x72,
        0x82, 0x09, 0x0a, 0x16, 0x17, 0x18, 0x19, 0x1a, 0x25, 0x26, 0x27, 0x28, 0x29, 0x2a, 0x34, 0x35, 0x36, 0x37,
        0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59,
        0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x83,
        0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3,
        0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3,
        0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe1, 0xe2,
        0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf1, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
    ];
    const AC_CHROMA_BITS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
    const AC_CHROMA: [u8; 162] = [
        0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71, 0x13, 0x22,
        0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xa1, 0xb1, 0xc1, 0x09, 0x23, 0x33, 0x52, 0xf0, 0x15, 0x62, 0x72, 0xd1,
        0x0a, 0x16, 0x24, 0x34, 0xe1, 0x25, 0xf1, 0x17, 0x18, 0x19, 0x1a, 0x26, 0x27, 0x28, 0x29, 0x2a, 0x35, 0x36,
        0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58,
        0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a,
        0x82, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a,
        0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba,
        0xc2, 0xc3, 0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda,
        0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
    ];
    let tables: [(u8, &[u8; 16], &[u8]); 4] = [
        (0x00, &DC_LUMA_BITS, &DC_VALUES),
        (0x10, &AC_LUMA_BITS, &AC_LUMA),
        (0x01, &DC_CHROMA_BITS, &DC_VALUES),
        (0x11, &AC_CHROMA_BITS, &AC_CHROMA),
    ];
    let len: usize = 2 + tables.iter().map(|t| 17 + t.2.len()).sum::<usize>();
    let mut seg = vec![0xFF, 0xC4, (len >> 8) as u8, len as u8];
    for (class_id, bits, values) in tables {
        seg.push(class_id);
        seg.extend_from_slice(bits);
        seg.extend_from_slice(values);
    }
    seg
}

/// Where the start-of-scan marker is, and whether Huffman tables came before it; `None` when
/// the marker structure is broken.
fn scan_markers(src: &[u8]) -> Option<(usize, bool)> {
    let (mut i, mut has_dht) = (2usize, false);
    while i + 4 <= src.len() {
        if src[i] != 0xFF {
            return None;
        }
        let marker = src[i + 1];
        if marker == 0xFF {
            // Fill byte.
            i += 1;
            continue;
        }
        if marker == 0xDA {
            return Some((i, has_dht));
        }
        has_dht |= marker == 0xC4;
        let len = usize::from(u16::from_be_bytes([src[i + 2], src[i + 3]]));
        if len < 2 {
            return None;
        }
        i += 2 + len;
    }
    None
}

/// One Motion-JPEG frame. Frames without Huffman tables get the standard ones (as UVC devices
/// expect). A corrupt or truncated frame is an error (the caller drops and counts it); a frame
/// of another size than `expected` (when given) too.
pub fn mjpeg_to_rgb(src: &[u8], expected: Option<(u32, u32)>, dst: &mut RgbImage) -> Result<(), ConvertError> {
    const F: &str = "MJPEG";
    if src.len() < 4 || src[0] != 0xFF || src[1] != 0xD8 {
        return Err(err(F, format!("no JPEG start marker in {} bytes", src.len())));
    }
    match scan_markers(src) {
        None => Err(err(F, format!("broken marker structure in {} bytes", src.len()))),
        Some((_, true)) => decode_jpeg(src, expected, dst),
        Some((sos, false)) => {
            let dht: &[u8] = &STANDARD_DHT;
            let mut full = Vec::with_capacity(src.len() + dht.len());
            full.extend_from_slice(&src[..sos]);
            full.extend_from_slice(dht);
            full.extend_from_slice(&src[sos..]);
            decode_jpeg(&full, expected, dst)
        }
    }
}

fn decode_jpeg(src: &[u8], expected: Option<(u32, u32)>, dst: &mut RgbImage) -> Result<(), ConvertError> {
    use image::ImageDecoder;
    const F: &str = "MJPEG";
    let decoder =
        image::codecs::jpeg::JpegDecoder::new(std::io::Cursor::new(src)).map_err(|e| err(F, e.to_string()))?;
    let (w, h) = decoder.dimensions();
    if let Some((ew, eh)) = expected
        && (w, h) != (ew, eh)
    {
        return Err(err(F, format!("{w}x{h}, expected {ew}x{eh}")));
    }
    sized(dst, w, h, F)?;
    match decoder.color_type() {
        image::ColorType::Rgb8 => decoder.read_image(dst.as_bytes_mut()).map_err(|e| err(F, e.to_string())),
        image::ColorType::L8 => {
            let mut gray = vec![0u8; w as usize * h as usize];
            decoder.read_image(&mut gray).map_err(|e| err(F, e.to_string()))?;
            for (px, g) in dst.as_bytes_mut().chunks_exact_mut(3).zip(gray) {
                px.fill(g);
            }
            Ok(())
        }
        other => Err(err(F, format!("unsupported JPEG colour type {other:?}"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Independent floating-point BT.601 limited-range reference.
    fn reference(y: u8, u: u8, v: u8) -> [f64; 3] {
        let (c, d, e) = (f64::from(y) - 16.0, f64::from(u) - 128.0, f64::from(v) - 128.0);
        let k = 255.0 / 219.0;
        [
            (k * c + 1.596_027 * e).clamp(0.0, 255.0),
            (k * c - 0.391_762 * d - 0.812_968 * e).clamp(0.0, 255.0),
            (k * c + 2.017_232 * d).clamp(0.0, 255.0),
        ]
    }

    #[test]
    fn known_colours_convert_exactly() {
        assert_eq!(yuv_to_rgb(16, 128, 128), [0, 0, 0]);
        assert_eq!(yuv_to_rgb(235, 128, 128), [255, 255, 255]);
        assert_eq!(yuv_to_rgb(126, 128, 128), [128, 128, 128]);
        assert_eq!(yuv_to_rgb(81, 90, 240), [255, 0, 0]);
        assert_eq!(yuv_to_rgb(145, 54, 34), [0, 255, 1]);
        assert_eq!(yuv_to_rgb(41, 240, 110), [0, 0, 255]);
    }

    #[test]
    fn the_integer_transform_tracks_the_reference_everywhere() {
        for y in (0..=255u8).step_by(3) {
            for u in (0..=255u8).step_by(5) {
                for v in (0..=255u8).step_by(7) {
                    let got = yuv_to_rgb(y, u, v);
                    let want = reference(y, u, v);
                    for c in 0..3 {
                        assert!((f64::from(got[c]) - want[c]).abs() <= 1.0, "{y} {u} {v}: {got:?} {want:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn yuyv_and_nv12_layouts_are_read_right() {
        // 4x2: left half grey, right half red, in both layouts.
        let (w, h) = (4u32, 2u32);
        let yuyv: Vec<u8> = (0..h).flat_map(|_| [126, 128, 126, 128, 81, 90, 81, 240]).collect();
        let mut a = RgbImage::with_capacity(8);
        yuyv_to_rgb(&yuyv, w, h, 8, &mut a).expect("converts");
        let mut nv12 = vec![126, 126, 81, 81, 126, 126, 81, 81];
        nv12.extend([128, 128, 90, 240]);
        let mut b = RgbImage::with_capacity(8);
        nv12_to_rgb(&nv12, w, h, 4, &mut b).expect("converts");
        assert_eq!(a.pixel(0, 1), [128, 128, 128]);
        assert_eq!(b.pixel(0, 1), [128, 128, 128]);
        assert_eq!(b.pixel(3, 0), [255, 0, 0]);
        // YUYV shares chroma per pixel pair: the first pair took (U, V) = (128, 128) and the
        // second (90, 240).
        assert_eq!(a.pixel(2, 0), [255, 0, 0]);
        assert_eq!(a.pixel(3, 1), [255, 0, 0]);
    }

    #[test]
    fn row_padding_is_skipped() {
        let (w, h, stride) = (2u32, 2u32, 8usize);
        let mut src = vec![0u8; stride * 2];
        src[..6].copy_from_slice(&[1, 2, 3, 4, 5, 6]);
        src[stride..stride + 6].copy_from_slice(&[7, 8, 9, 10, 11, 12]);
        let mut out = RgbImage::with_capacity(4);
        rgb24_to_rgb(&src, w, h, stride, &mut out).expect("converts");
        assert_eq!(out.as_bytes(), &[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
    }

    #[test]
    fn short_buffers_are_errors_not_panics() {
        let mut out = RgbImage::with_capacity(640 * 480);
        let e = yuyv_to_rgb(&[0; 1000], 640, 480, 1280, &mut out).expect_err("short").to_string();
        assert_eq!(e, "YUYV frame: 1000 bytes, expected 614400 for 640x480");
        assert!(nv12_to_rgb(&[0; 10], 640, 480, 640, &mut out).is_err());
        assert!(rgb24_to_rgb(&[0; 10], 640, 480, 1920, &mut out).is_err());
        let mut small = RgbImage::with_capacity(4);
        assert!(rgb24_to_rgb(&[0; 12 * 4], 4, 4, 12, &mut small).is_err(), "destination too small");
    }

    #[test]
    fn mjpeg_decodes_and_corrupt_frames_are_rejected() {
        let mut img = image::RgbImage::new(32, 24);
        for (x, y, p) in img.enumerate_pixels_mut() {
            *p = image::Rgb([(x * 8) as u8, (y * 10) as u8, 100]);
        }
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95).encode_image(&img).expect("encode");
        let mut out = RgbImage::with_capacity(32 * 24);
        mjpeg_to_rgb(&jpeg, Some((32, 24)), &mut out).expect("decodes");
        let err: f64 =
            out.as_bytes().iter().zip(img.as_raw()).map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs()).sum::<f64>()
                / out.as_bytes().len() as f64;
        assert!(err < 4.0, "mean abs error {err}");
        assert!(mjpeg_to_rgb(&jpeg[..jpeg.len() / 3], None, &mut out).is_err(), "truncated");
        assert!(mjpeg_to_rgb(b"\xFF\xD8garbage", None, &mut out).is_err(), "garbage after SOI");
        assert!(mjpeg_to_rgb(&[0u8; 100], None, &mut out).is_err(), "no SOI");
        let e = mjpeg_to_rgb(&jpeg, Some((64, 48)), &mut out).expect_err("wrong size").to_string();
        assert_eq!(e, "MJPEG frame: 32x24, expected 64x48");
    }

    #[test]
    fn mjpeg_without_huffman_tables_decodes_with_the_standard_ones() {
        let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 77]));
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90).encode_image(&img).expect("encode");
        // Strip every DHT segment, as UVC cameras send their frames.
        let mut stripped = jpeg[..2].to_vec();
        let mut i = 2;
        while i + 4 <= jpeg.len() {
            let marker = jpeg[i + 1];
            if marker == 0xDA {
                stripped.extend_from_slice(&jpeg[i..]);
                break;
            }
            let len = usize::from(u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]));
            if marker != 0xC4 {
                stripped.extend_from_slice(&jpeg[i..i + 2 + len]);
            }
            i += 2 + len;
        }
        assert!(stripped.len() < jpeg.len() && scan_markers(&stripped).is_some_and(|(_, dht)| !dht));
        let (mut a, mut b) = (RgbImage::with_capacity(64 * 48), RgbImage::with_capacity(64 * 48));
        mjpeg_to_rgb(&jpeg, None, &mut a).expect("with tables");
        mjpeg_to_rgb(&stripped, None, &mut b).expect("without tables");
        // The encoder used the standard tables, so both decode to the same pixels.
        assert_eq!(a.as_bytes(), b.as_bytes());
    }
}
