//! Texture atlases of mesh chunks: each chunk's GLB carries crops of the keyframe textures that
//! see it best, so a viewer shows the keyframes' full (super-resolved) resolution rather than
//! one colour per vertex (about one per voxel).
//!
//! For one chunk, after its vertices were coloured ([`crate::mapper::colour_from_keyframes`]
//! records which held keyframe sees each vertex best):
//!
//! 1. The keyframes that are best for the most vertices are chosen, at most [`MAX_CROPS`].
//! 2. Each triangle goes to the first of those keyframes that sees all three of its vertices
//!    (inside the optics' circle, not occluded), trying its own vertices' best keyframes first.
//!    A triangle none sees whole stays *plain*: vertex colours only.
//! 3. Each keyframe's triangles cover a rectangle of its texture (plus a border of
//!    [`PAD`] texels); the rectangles are packed in rows into one image of at most
//!    `mesh.atlas_max_px` a side, halving the resolution of every crop (2×2 box filter) until
//!    they fit, and the image is JPEG-encoded at `mesh.atlas_quality` ([`encode_jpeg`]).
//! 4. Textured triangles get their own vertices (a vertex shared by two crops is copied), each
//!    with atlas coordinates; the glTF convention applies (origin at the top-left corner, texel
//!    centres at half-integers over the atlas size).

use crate::keyframes::KeyframeMap;
use crate::volume::Mesh;

/// No keyframe sees the vertex (in [`crate::mapper::colour_from_keyframes`]'s best slots).
pub const NO_SLOT: u16 = u16::MAX;
/// Most keyframe crops in one chunk's atlas.
pub const MAX_CROPS: usize = 4;
/// Texels of border around each crop, so bilinear filtering never reads the next crop.
pub const PAD: f32 = 2.0;
/// Coarsest level tried: crops down to 1/64 of the keyframe texture's resolution.
const MAX_LEVEL: u32 = 6;

/// Why an atlas could not be made.
#[derive(Debug, thiserror::Error)]
pub enum AtlasError {
    /// Larger than JPEG allows.
    #[error("an atlas of {0}x{1} texels is larger than JPEG's 65,535 a side")]
    TooLarge(u32, u32),
    /// The encoder failed.
    #[error("cannot encode the atlas as JPEG: {0}")]
    Jpeg(#[from] jpeg_encoder::EncodingError),
}

/// The image format of an atlas.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AtlasFormat {
    /// `image/jpeg` (what the mapper writes).
    Jpeg,
    /// `image/png` (accepted in GLB read from elsewhere).
    Png,
}

impl AtlasFormat {
    /// The glTF MIME type.
    pub fn mime(self) -> &'static str {
        match self {
            Self::Jpeg => "image/jpeg",
            Self::Png => "image/png",
        }
    }
}

/// How a chunk is textured: the triangles that one keyframe crop covers, with atlas
/// coordinates, and the rest with vertex colours. Both refer to the chunk mesh's vertices.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkTexture {
    /// Vertices of the textured triangles: each copies mesh vertex `source[i]`...
    pub source: Vec<u32>,
    /// ...at atlas coordinates `uvs[i]` (0 to 1, origin top-left).
    pub uvs: Vec<[f32; 2]>,
    /// Textured triangles, three indices into `source` each.
    pub indices: Vec<u32>,
    /// Vertices of the plain triangles (vertex colours only): mesh vertex `plain_source[i]`.
    pub plain_source: Vec<u32>,
    /// Plain triangles, three indices into `plain_source` each.
    pub plain_indices: Vec<u32>,
    /// The encoded atlas.
    pub image: Vec<u8>,
    /// Its format.
    pub format: AtlasFormat,
    /// Atlas width in texels.
    pub width: u32,
    /// Atlas height in texels.
    pub height: u32,
}

impl ChunkTexture {
    /// Textured triangles.
    pub fn textured_faces(&self) -> usize {
        self.indices.len() / 3
    }

    /// Surface of the textured triangles, mm², given the chunk mesh.
    pub fn textured_area_mm2(&self, mesh: &Mesh) -> f64 {
        let p = |i: u32| {
            let s = self.source.get(i as usize).copied().unwrap_or(0) as usize;
            nalgebra::Vector3::from(mesh.positions.get(s).copied().unwrap_or_default()).cast::<f64>()
        };
        self.indices.chunks_exact(3).map(|t| 0.5 * (p(t[1]) - p(t[0])).cross(&(p(t[2]) - p(t[0]))).norm()).sum()
    }

    /// Atlas texels per mm² of textured surface (area-weighted over the textured triangles),
    /// given the chunk mesh the texture belongs to; `None` when nothing is textured.
    pub fn texels_per_mm2(&self, mesh: &Mesh) -> Option<f64> {
        let (mut texels, mut mm2) = (0.0f64, 0.0f64);
        let (w, h) = (f64::from(self.width), f64::from(self.height));
        for t in self.indices.chunks_exact(3) {
            let get = |i: u32| {
                let v = i as usize;
                let p = self.source.get(v).and_then(|&s| mesh.positions.get(s as usize));
                (p.copied(), self.uvs.get(v).copied())
            };
            let (Some(a), Some(b), Some(c)) = (get(t[0]).0, get(t[1]).0, get(t[2]).0) else { continue };
            let (Some(ua), Some(ub), Some(uc)) = (get(t[0]).1, get(t[1]).1, get(t[2]).1) else { continue };
            let d =
                |p: [f32; 3], q: [f32; 3]| nalgebra::Vector3::new(q[0] - p[0], q[1] - p[1], q[2] - p[2]).cast::<f64>();
            mm2 += 0.5 * d(a, b).cross(&d(a, c)).norm();
            let (ex, ey) = (f64::from(ub[0] - ua[0]) * w, f64::from(ub[1] - ua[1]) * h);
            let (fx, fy) = (f64::from(uc[0] - ua[0]) * w, f64::from(uc[1] - ua[1]) * h);
            texels += 0.5 * (ex * fy - ey * fx).abs();
        }
        (mm2 > 0.0).then(|| texels / mm2)
    }
}

/// Settings (from `[mesh]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AtlasParams {
    /// Largest side of the atlas, texels.
    pub max_px: u32,
    /// JPEG quality, 1 to 100.
    pub quality: u8,
}

/// Buffers reused from chunk to chunk.
#[derive(Debug, Default)]
pub struct AtlasScratch {
    /// Per chosen keyframe and vertex: texture coordinates, NaN where not seen.
    coords: Vec<[f32; 2]>,
    /// Per triangle: the crop it went to, or `u8::MAX` for plain.
    group: Vec<u8>,
    /// Vertex → new index, `u32::MAX` before it is copied.
    remap: Vec<u32>,
    /// The atlas before encoding, RGB.
    rgb: Vec<u8>,
    /// Per atlas texel of one row: sums of the box filter.
    sums: Vec<u32>,
}

/// A rectangle of one keyframe texture, and where it goes in the atlas.
#[derive(Debug, Clone, Copy, Default)]
struct Crop {
    slot: usize,
    x0: u32,
    y0: u32,
    w: u32,
    h: u32,
    ax: u32,
    ay: u32,
}

/// Builds the texture of `mesh` from the keyframes of `map`; `best` holds, per vertex, the
/// slot of the keyframe that colours it ([`NO_SLOT`] for none). `Ok(None)` when no keyframe
/// sees a whole triangle.
pub fn build(
    mesh: &Mesh,
    best: &[u16],
    map: &KeyframeMap,
    params: &AtlasParams,
    scratch: &mut AtlasScratch,
) -> Result<Option<ChunkTexture>, AtlasError> {
    let n = mesh.positions.len();
    if n == 0 || best.len() != n || mesh.indices.is_empty() {
        return Ok(None);
    }
    // 1. The keyframes best for the most vertices.
    let mut votes = [0u32; config::MAX_KEYFRAMES + 1];
    for &b in best {
        if let Some(v) = votes.get_mut(b as usize) {
            *v += 1;
        }
    }
    let mut chosen: Vec<usize> = Vec::with_capacity(MAX_CROPS);
    for _ in 0..MAX_CROPS {
        let top = (0..votes.len()).filter(|&s| votes[s] > 0).max_by_key(|&s| (votes[s], std::cmp::Reverse(s)));
        let Some(s) = top else { break };
        votes[s] = 0;
        if map.get(s).is_some_and(|k| !k.texture.is_empty()) {
            chosen.push(s);
        }
    }
    if chosen.is_empty() {
        return Ok(None);
    }
    // 2. Where each chosen keyframe sees each vertex, in its texture's pixels.
    scratch.coords.clear();
    scratch.coords.resize(chosen.len() * n, [f32::NAN; 2]);
    for (g, &slot) in chosen.iter().enumerate() {
        let Some(k) = map.get(slot) else { continue };
        let (tw, th) = (k.texture.width() as f32, k.texture.height() as f32);
        let m = k.mapping;
        for (i, p) in mesh.positions.iter().enumerate() {
            let Some((u, v, _)) = k.sees(&nalgebra::Point3::from(*p)) else { continue };
            let tx = (u + 0.5 - m.x0) * m.scale - 0.5;
            let ty = (v + 0.5 - m.y0) * m.scale - 0.5;
            if tx >= 0.0 && ty >= 0.0 && tx <= tw - 1.0 && ty <= th - 1.0 {
                scratch.coords[g * n + i] = [tx, ty];
            }
        }
    }
    let seen = |g: usize, v: u32| !scratch.coords[g * n + v as usize][0].is_nan();
    let group_of = |s: u16| chosen.iter().position(|&c| c == s as usize);
    scratch.group.clear();
    let mut any = false;
    for t in mesh.indices.chunks_exact(3) {
        let own = t.iter().filter_map(|&v| best.get(v as usize).and_then(|&s| group_of(s)));
        let g = own.chain(0..chosen.len()).find(|&g| t.iter().all(|&v| seen(g, v)));
        any |= g.is_some();
        scratch.group.push(g.map_or(u8::MAX, |g| g as u8));
    }
    if !any {
        return Ok(None);
    }
    // 3. The rectangle each crop covers, then the packing.
    let mut crops: Vec<Crop> = Vec::with_capacity(chosen.len());
    for (g, &slot) in chosen.iter().enumerate() {
        // One crop per chosen keyframe, in order (an empty one covers nothing).
        let Some(k) = map.get(slot) else {
            crops.push(Crop { slot, ..Default::default() });
            continue;
        };
        let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
        for (t, &tg) in mesh.indices.chunks_exact(3).zip(&scratch.group) {
            if tg as usize != g {
                continue;
            }
            for &v in t {
                let c = scratch.coords[g * n + v as usize];
                for a in 0..2 {
                    lo[a] = lo[a].min(c[a]);
                    hi[a] = hi[a].max(c[a]);
                }
            }
        }
        if lo[0] > hi[0] {
            crops.push(Crop { slot, ..Default::default() });
            continue;
        }
        let (tw, th) = (k.texture.width(), k.texture.height());
        let x0 = (lo[0] - PAD).floor().max(0.0) as u32;
        let y0 = (lo[1] - PAD).floor().max(0.0) as u32;
        let x1 = ((hi[0] + PAD).ceil() as u32).min(tw - 1);
        let y1 = ((hi[1] + PAD).ceil() as u32).min(th - 1);
        crops.push(Crop { slot, x0, y0, w: x1 - x0 + 1, h: y1 - y0 + 1, ax: 0, ay: 0 });
    }
    let max = params.max_px.max(16);
    let Some((level, aw, ah)) = (0..=MAX_LEVEL).find_map(|l| pack(&mut crops, l, max).map(|(w, h)| (l, w, h))) else {
        return Ok(None);
    };
    // The atlas image: each crop at 1/2^level, by box filter.
    let f = 1u32 << level;
    scratch.rgb.clear();
    scratch.rgb.resize(aw as usize * ah as usize * 3, 0);
    for c in crops.iter().filter(|c| c.w > 0) {
        let Some(k) = map.get(c.slot) else { continue };
        let tex = &k.texture;
        let (cw, ch) = (c.w.div_ceil(f) as usize, c.h.div_ceil(f) as usize);
        let row_bytes = aw as usize * 3;
        let (x0, x1) = (c.x0 as usize * 3, (c.x0 + c.w) as usize * 3);
        let sums = &mut scratch.sums;
        sums.clear();
        sums.resize(cw * 3, 0);
        for j in 0..ch {
            let o = (c.ay as usize + j) * row_bytes + c.ax as usize * 3;
            let dst = &mut scratch.rgb[o..o + cw * 3];
            let rows = (c.y0 + j as u32 * f)..(c.y0 + (j as u32 + 1) * f).min(c.y0 + c.h);
            if f == 1 {
                dst.copy_from_slice(&tex.row(rows.start)[x0..x1]);
                continue;
            }
            // Box filter: sums over the rows, then one division per texel.
            sums.fill(0);
            let n_rows = rows.len();
            for y in rows {
                let src = &tex.row(y)[x0..x1];
                for (i, px) in src.chunks_exact(3).enumerate() {
                    let d = &mut sums[(i / f as usize) * 3..(i / f as usize) * 3 + 3];
                    d[0] += u32::from(px[0]);
                    d[1] += u32::from(px[1]);
                    d[2] += u32::from(px[2]);
                }
            }
            for (i, out) in dst.chunks_exact_mut(3).enumerate() {
                let cols = (c.w as usize - i * f as usize).min(f as usize);
                let cnt = (cols * n_rows) as u32;
                for a in 0..3 {
                    out[a] = ((sums[i * 3 + a] + cnt / 2) / cnt.max(1)) as u8;
                }
            }
        }
    }
    let image = encode_jpeg(&scratch.rgb, aw, ah, params.quality)?;
    // 4. The vertices of each crop's triangles, with atlas coordinates, and the plain ones.
    let s = 1.0 / f as f32;
    let mut out = ChunkTexture {
        source: Vec::new(),
        uvs: Vec::new(),
        indices: Vec::new(),
        plain_source: Vec::new(),
        plain_indices: Vec::new(),
        image,
        format: AtlasFormat::Jpeg,
        width: aw,
        height: ah,
    };
    for g in 0..=crops.len() {
        let want = if g == crops.len() { u8::MAX } else { g as u8 };
        scratch.remap.clear();
        scratch.remap.resize(n, u32::MAX);
        for (t, &tg) in mesh.indices.chunks_exact(3).zip(&scratch.group) {
            if tg != want {
                continue;
            }
            for &v in t {
                let r = &mut scratch.remap[v as usize];
                if *r == u32::MAX {
                    if want == u8::MAX {
                        *r = out.plain_source.len() as u32;
                        out.plain_source.push(v);
                    } else {
                        let c = &crops[g];
                        let [tx, ty] = scratch.coords[g * n + v as usize];
                        let u = (c.ax as f32 + (tx - c.x0 as f32 + 0.5) * s) / aw as f32;
                        let w = (c.ay as f32 + (ty - c.y0 as f32 + 0.5) * s) / ah as f32;
                        *r = out.source.len() as u32;
                        out.source.push(v);
                        out.uvs.push([u, w]);
                    }
                }
                if want == u8::MAX { out.plain_indices.push(*r) } else { out.indices.push(*r) }
            }
        }
    }
    Ok(Some(out))
}

/// An RGB8 image of `width × height` (at most 65,535 a side) as baseline JPEG at `quality`
/// (1 to 100), chroma subsampled 4:2:0. An atlas is at the keyframe texture's resolution (×2
/// of the raw frame with SR), so 4:2:0 keeps its colour at the raw frame's resolution, which is
/// as much as a camera's 4:2:2 or 4:2:0 video carries; it encodes about twice as fast as 4:4:4.
pub fn encode_jpeg(rgb: &[u8], width: u32, height: u32, quality: u8) -> Result<Vec<u8>, AtlasError> {
    let (Ok(w), Ok(h)) = (u16::try_from(width), u16::try_from(height)) else {
        return Err(AtlasError::TooLarge(width, height));
    };
    let mut out = Vec::with_capacity(rgb.len() / 8);
    let mut e = jpeg_encoder::Encoder::new(&mut out, quality.clamp(1, 100));
    e.set_sampling_factor(jpeg_encoder::SamplingFactor::R_4_2_0);
    e.encode(rgb, w, h, jpeg_encoder::ColorType::Rgb)?;
    Ok(out)
}

/// Packs the crops at 1/2^`level` of their size into rows (tallest first) no wider and no
/// taller than `max`; sets each crop's place and returns the atlas size, or `None` when they
/// do not fit.
fn pack(crops: &mut [Crop], level: u32, max: u32) -> Option<(u32, u32)> {
    let f = 1u32 << level;
    let size = |c: &Crop| (c.w.div_ceil(f), c.h.div_ceil(f));
    let mut order: Vec<usize> = (0..crops.len()).filter(|&i| crops[i].w > 0).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(size(&crops[i]).1));
    let (mut x, mut y, mut row_h, mut width) = (0u32, 0u32, 0u32, 0u32);
    for i in order {
        let (w, h) = size(&crops[i]);
        if w > max {
            return None;
        }
        if x + w > max {
            y += row_h;
            x = 0;
            row_h = 0;
        }
        crops[i].ax = x;
        crops[i].ay = y;
        x += w;
        row_h = row_h.max(h);
        width = width.max(x);
    }
    let height = y + row_h;
    (height <= max && width > 0).then_some((width, height))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::keyframes::Keyframe;
    use crate::mapper::colour_from_keyframes;
    use crate::volume::ChunkId;
    use crate::{TextureMapping, sample_texture};
    use endo_core::camera::CameraModel;
    use nalgebra::{Isometry3, Translation3};

    const W: u32 = 160;
    const H: u32 = 120;

    /// A smooth colour pattern that survives JPEG: red across, green down, blue in waves.
    fn pattern(x: u32, y: u32) -> [u8; 3] {
        let b = 128.0 + 60.0 * (x as f32 / 9.0).sin() * (y as f32 / 11.0).cos();
        [(x * 255 / (2 * W)) as u8, (y * 255 / (2 * H)) as u8, b as u8]
    }

    /// A keyframe at `x_mm` looking along z at a wall 60 mm away, with a ×2 texture.
    fn keyframe(id: u32, x_mm: f64) -> Keyframe {
        let mut k = Keyframe::with_capacity((W * H * 4) as usize, (W * H) as usize);
        k.id = id;
        k.world_from_camera = Isometry3::from_parts(Translation3::new(x_mm, 0.0, 0.0), Default::default());
        k.camera = CameraModel { fx: 100.0, fy: 100.0, cx: 79.5, cy: 59.5, distortion: [0.0; 5] };
        k.raw_width = W;
        k.raw_height = H;
        k.texture.set_size(2 * W, 2 * H).expect("fits");
        let tex = k.texture.as_bytes_mut();
        for y in 0..2 * H {
            for x in 0..2 * W {
                let o = ((y * 2 * W + x) * 3) as usize;
                tex[o..o + 3].copy_from_slice(&pattern(x, y));
            }
        }
        k.mapping = TextureMapping { x0: 0.0, y0: 0.0, scale: 2.0 };
        k.depth.resize((W * H) as usize, 60.0);
        k.depth_width = W;
        k.depth_height = H;
        k
    }

    /// A patch of the wall, 1 mm grid over x, y in 2..30 mm (chunk 0_0_1 at 1 mm voxels).
    fn patch() -> Mesh {
        let mut m = Mesh::default();
        let n = 29u32;
        for j in 0..n {
            for i in 0..n {
                m.positions.push([2.0 + i as f32, 2.0 + j as f32, 60.0]);
                m.normals.push([0.0, 0.0, -1.0]);
                m.colours.push([0; 3]);
            }
        }
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let a = j * n + i;
                m.indices.extend_from_slice(&[a, a + n, a + 1, a + 1, a + n, a + n + 1]);
            }
        }
        m
    }

    /// Samples `img` bilinearly at atlas coordinates `uv`.
    fn at(img: &image::RgbImage, uv: [f32; 2]) -> [f32; 3] {
        let (x, y) = (uv[0] * img.width() as f32 - 0.5, uv[1] * img.height() as f32 - 0.5);
        let x0 = (x.floor().max(0.0) as u32).min(img.width() - 1);
        let y0 = (y.floor().max(0.0) as u32).min(img.height() - 1);
        let (x1, y1) = ((x0 + 1).min(img.width() - 1), (y0 + 1).min(img.height() - 1));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let p = |x, y, c| f32::from(img.get_pixel(x, y)[c]);
        std::array::from_fn(|c| {
            (p(x0, y0, c) * (1.0 - fx) + p(x1, y0, c) * fx) * (1.0 - fy)
                + (p(x0, y1, c) * (1.0 - fx) + p(x1, y1, c) * fx) * fy
        })
    }

    /// Builds the patch's atlas from keyframes at the given x offsets.
    fn textured(cams: &[f64], max_px: u32) -> (Mesh, KeyframeMap) {
        let mut map = KeyframeMap::new(4, 0.99, (W * H * 4) as usize, (W * H) as usize);
        for (i, &x) in cams.iter().enumerate() {
            map.insert(&keyframe(i as u32, x)).expect("fits");
        }
        let mut mesh = patch();
        let mut best = Vec::new();
        colour_from_keyframes(&mut mesh, &map, ChunkId([0, 0, 1]), 1.0, &mut best);
        let params = AtlasParams { max_px, quality: 90 };
        let t = build(&mesh, &best, &map, &params, &mut AtlasScratch::default()).expect("encodes");
        mesh.texture = t.map(Box::new);
        (mesh, map)
    }

    #[test]
    fn the_atlas_shows_what_the_keyframe_shows_at_every_textured_vertex() {
        for max_px in [512, 64] {
            let (mesh, map) = textured(&[0.0], max_px);
            let t = mesh.texture.as_deref().expect("a texture");
            assert!(t.width <= max_px && t.height <= max_px, "{}x{} for {max_px}", t.width, t.height);
            assert_eq!(t.textured_faces(), mesh.faces(), "one keyframe sees the whole patch");
            assert!(t.plain_indices.is_empty());
            let img = image::load_from_memory(&t.image).expect("a JPEG").to_rgb8();
            assert_eq!((img.width(), img.height()), (t.width, t.height));
            let k = map.get(map.held().next().expect("held").0).expect("keyframe");
            // Mean difference at the vertices' atlas coordinates, and with them 3 texels off.
            let err = |shift: f32| {
                let mut sum = 0.0f32;
                for (i, &v) in t.source.iter().enumerate() {
                    let (u, w, _) = k.sees(&nalgebra::Point3::from(mesh.positions[v as usize])).expect("seen");
                    let want = sample_texture(&k.texture, &k.mapping, u, w).expect("inside");
                    let uv = [t.uvs[i][0] + shift / t.width as f32, t.uvs[i][1]];
                    let got = at(&img, uv);
                    sum += (0..3).map(|c| (got[c] - f32::from(want[c])).abs()).sum::<f32>() / 3.0;
                }
                sum / t.source.len() as f32
            };
            let (right, off) = (err(0.0), err(3.0));
            // JPEG at quality 90 (4:2:0), and at 64 px a box-filtered copy of a smooth pattern.
            let tol = if max_px == 512 { 2.0 } else { 4.0 };
            assert!(
                right <= tol && off > 2.0 * right,
                "atlas against keyframe: {right} levels, {off} 3 texels off, at {max_px} px"
            );
            // Full resolution: the ×2 texture at 60 mm with fx 100 is (200/60)² texels per mm².
            let d = t.texels_per_mm2(&mesh).expect("textured");
            if max_px == 512 {
                assert!((d - (200.0f64 / 60.0).powi(2)).abs() < 0.3, "{d} texels/mm²");
            } else {
                assert!(d < 11.1 / 2.0, "downsampled: {d} texels/mm²");
            }
        }
    }

    #[test]
    fn triangles_no_keyframe_sees_whole_keep_vertex_colours_and_none_is_lost() {
        // The camera 70 mm to the right sees only the patch's right edge (x > 22 mm).
        let (mesh, _) = textured(&[70.0], 512);
        let t = mesh.texture.as_deref().expect("a texture");
        let plain = t.plain_indices.len() / 3;
        assert!(t.textured_faces() > 0 && plain > 0, "{} textured, {plain} plain", t.textured_faces());
        assert_eq!(t.textured_faces() + plain, mesh.faces(), "every triangle once");
        // Every triangle of the mesh appears once, as the same three vertices.
        let mut all: Vec<[u32; 3]> =
            t.indices.chunks_exact(3).map(|c| [0, 1, 2].map(|j| t.source[c[j] as usize])).collect();
        all.extend(t.plain_indices.chunks_exact(3).map(|c| [0, 1, 2].map(|j| t.plain_source[c[j] as usize])));
        let mut want: Vec<[u32; 3]> = mesh.indices.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        all.sort_unstable();
        want.sort_unstable();
        assert_eq!(all, want);
        // No keyframe at all sees the patch: no texture.
        let (mesh, _) = textured(&[400.0], 512);
        assert!(mesh.texture.is_none());
    }

    #[test]
    fn crops_pack_in_rows_and_halve_until_they_fit() {
        let crop = |w, h| Crop { w, h, ..Default::default() };
        let mut c = vec![crop(300, 200), crop(300, 100), crop(100, 50)];
        // 300 + 300 > 512: a second row.
        assert_eq!(pack(&mut c, 0, 512), Some((400, 300)));
        assert_eq!((c[0].ax, c[0].ay, c[1].ax, c[1].ay, c[2].ax, c[2].ay), (0, 0, 0, 200, 300, 200));
        assert_eq!(pack(&mut c, 0, 256), None, "a crop wider than the atlas");
        assert_eq!(pack(&mut c, 1, 256), Some((200, 150)));
        assert_eq!((c[1].ax, c[1].ay), (0, 100));
    }
}
