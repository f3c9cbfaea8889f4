//! A software rendering of map chunks from a pinhole camera, as a glTF viewer draws them: the
//! textured triangles sample their atlas bilinearly (clamped at its edges, no mipmaps, as the
//! GLB's sampler asks), the others interpolate their vertex colours, and the nearest surface
//! wins. Used by `mesh-eval --views` to compare the textured map with the simulator's true
//! high-resolution view of a pose no keyframe had.
//!
//! Conventions: pixel centres at integer coordinates (`u = fx·x/z + cx`, as
//! [`endo_core::frame::Intrinsics`]), attributes interpolated perspective-correctly, atlas
//! coordinates as glTF's (origin at the top-left corner, texel centres at half-integers over
//! the atlas size).

use endo_core::frame::Intrinsics;
use endo_map::Mesh;
use nalgebra::{Isometry3, Point3};

/// Surfaces nearer the camera than this (mm) are not drawn.
const NEAR_MM: f32 = 1.0;

/// A decoded atlas: RGB8, row-major.
pub struct Texture {
    /// Width in texels.
    pub width: u32,
    /// Height in texels.
    pub height: u32,
    /// RGB bytes.
    pub rgb: Vec<u8>,
}

impl Texture {
    /// Decodes a chunk's atlas (JPEG or PNG).
    pub fn decode(bytes: &[u8]) -> Result<Self, image::ImageError> {
        let img = image::load_from_memory(bytes)?.to_rgb8();
        Ok(Self { width: img.width(), height: img.height(), rgb: img.into_raw() })
    }

    /// Bilinear sample at atlas coordinates (0 to 1), clamped at the edges; black for an empty
    /// atlas.
    fn sample(&self, uv: [f32; 2]) -> [f32; 3] {
        let (w, h) = (self.width as usize, self.height as usize);
        if w == 0 || h == 0 || self.rgb.len() < w * h * 3 {
            return [0.0; 3];
        }
        let x = (uv[0] * self.width as f32 - 0.5).clamp(0.0, (w - 1) as f32);
        let y = (uv[1] * self.height as f32 - 0.5).clamp(0.0, (h - 1) as f32);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (tx, ty) = (x - x0 as f32, y - y0 as f32);
        let px = |x: usize, y: usize, c: usize| f32::from(self.rgb[(y * w + x) * 3 + c]);
        std::array::from_fn(|c| {
            let top = px(x0, y0, c) * (1.0 - tx) + px(x1, y0, c) * tx;
            let bottom = px(x0, y1, c) * (1.0 - tx) + px(x1, y1, c) * tx;
            top * (1.0 - ty) + bottom * ty
        })
    }
}

/// One rendered view.
pub struct Rendered {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// RGB, 0 to 255 (unrounded), 3 per pixel; 0 where nothing was drawn.
    pub rgb: Vec<f32>,
    /// Z-depth of the surface drawn, mm; infinite where nothing was drawn.
    pub depth_mm: Vec<f32>,
    /// Drawn from an atlas (else from vertex colours or not at all).
    pub textured: Vec<bool>,
}

impl Rendered {
    /// True where a surface was drawn.
    pub fn covered(&self, i: usize) -> bool {
        self.depth_mm[i].is_finite()
    }
}

/// A projected vertex: pixel position, 1/z, and its attributes divided by z.
#[derive(Clone, Copy)]
struct Projected {
    x: f32,
    y: f32,
    inv_z: f32,
    attr: [f32; 3],
}

/// What a triangle's interpolated attributes are.
#[derive(Clone, Copy)]
enum Paint<'a> {
    Colour,
    Atlas(&'a Texture),
}

/// Renders `chunks` (each with its decoded atlas, if any) seen from `cam_from_world` through
/// the pinhole `k`.
pub fn render(chunks: &[(&Mesh, Option<&Texture>)], k: &Intrinsics, cam_from_world: &Isometry3<f64>) -> Rendered {
    let (w, h) = (k.width as usize, k.height as usize);
    let mut out = Rendered {
        width: k.width,
        height: k.height,
        rgb: vec![0.0; w * h * 3],
        depth_mm: vec![f32::INFINITY; w * h],
        textured: vec![false; w * h],
    };
    let m = cam_from_world.cast::<f32>();
    let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32);
    let mut cam: Vec<Point3<f32>> = Vec::new();
    for &(mesh, atlas) in chunks {
        cam.clear();
        cam.extend(mesh.positions.iter().map(|p| m * Point3::from(*p)));
        let project = |v: usize, attr: [f32; 3]| -> Option<Projected> {
            let p = cam.get(v)?;
            if !(p.z >= NEAR_MM) {
                return None;
            }
            let inv_z = 1.0 / p.z;
            Some(Projected { x: fx * p.x * inv_z + cx, y: fy * p.y * inv_z + cy, inv_z, attr: attr.map(|a| a * inv_z) })
        };
        let colour = |v: usize| mesh.colours.get(v).map_or([0.0; 3], |c| c.map(f32::from));
        let textured = mesh.texture.as_deref().zip(atlas).filter(|(t, _)| !t.indices.is_empty());
        match textured {
            Some((t, tex)) => {
                for tri in t.indices.as_chunks::<3>().0 {
                    let vs = tri.map(|i| {
                        let i = i as usize;
                        let (src, uv) = (t.source.get(i)?, t.uvs.get(i)?);
                        project(*src as usize, [uv[0], uv[1], 0.0])
                    });
                    if let [Some(a), Some(b), Some(c)] = vs {
                        raster(&mut out, [a, b, c], Paint::Atlas(tex));
                    }
                }
                for tri in t.plain_indices.as_chunks::<3>().0 {
                    let vs = tri.map(|i| {
                        let v = *t.plain_source.get(i as usize)? as usize;
                        project(v, colour(v))
                    });
                    if let [Some(a), Some(b), Some(c)] = vs {
                        raster(&mut out, [a, b, c], Paint::Colour);
                    }
                }
            }
            None => {
                for tri in mesh.indices.as_chunks::<3>().0 {
                    let vs = tri.map(|v| project(v as usize, colour(v as usize)));
                    if let [Some(a), Some(b), Some(c)] = vs {
                        raster(&mut out, [a, b, c], Paint::Colour);
                    }
                }
            }
        }
    }
    out
}

/// Draws one triangle into `out` with a depth test.
fn raster(out: &mut Rendered, v: [Projected; 3], paint: Paint<'_>) {
    let (w, h) = (out.width as i64, out.height as i64);
    let edge = |a: &Projected, b: &Projected, x: f32, y: f32| (b.x - a.x) * (y - a.y) - (b.y - a.y) * (x - a.x);
    let area = edge(&v[0], &v[1], v[2].x, v[2].y);
    if !(area.abs() > 1e-12) {
        return;
    }
    let lo_x = v.iter().map(|p| p.x).fold(f32::INFINITY, f32::min).ceil().max(0.0) as i64;
    let hi_x = v.iter().map(|p| p.x).fold(f32::NEG_INFINITY, f32::max).floor().min((w - 1) as f32) as i64;
    let lo_y = v.iter().map(|p| p.y).fold(f32::INFINITY, f32::min).ceil().max(0.0) as i64;
    let hi_y = v.iter().map(|p| p.y).fold(f32::NEG_INFINITY, f32::max).floor().min((h - 1) as f32) as i64;
    for y in lo_y..=hi_y {
        for x in lo_x..=hi_x {
            let (px, py) = (x as f32, y as f32);
            // Barycentric weights of the vertex opposite each edge.
            let b0 = edge(&v[1], &v[2], px, py) / area;
            let b1 = edge(&v[2], &v[0], px, py) / area;
            let b2 = 1.0 - b0 - b1;
            if b0 < 0.0 || b1 < 0.0 || b2 < 0.0 {
                continue;
            }
            let inv_z = b0 * v[0].inv_z + b1 * v[1].inv_z + b2 * v[2].inv_z;
            let z = 1.0 / inv_z;
            let i = (y * w + x) as usize;
            if !(z < out.depth_mm[i]) {
                continue;
            }
            let attr: [f32; 3] =
                std::array::from_fn(|c| (b0 * v[0].attr[c] + b1 * v[1].attr[c] + b2 * v[2].attr[c]) * z);
            let rgb = match paint {
                Paint::Colour => attr,
                Paint::Atlas(t) => t.sample([attr[0], attr[1]]),
            };
            out.depth_mm[i] = z;
            out.rgb[i * 3..i * 3 + 3].copy_from_slice(&rgb);
            out.textured[i] = matches!(paint, Paint::Atlas(_));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use endo_map::atlas::{AtlasFormat, ChunkTexture};

    fn pinhole(w: u32, h: u32, f: f64) -> Intrinsics {
        Intrinsics {
            fx: f,
            fy: f,
            cx: (f64::from(w) - 1.0) / 2.0,
            cy: (f64::from(h) - 1.0) / 2.0,
            width: w,
            height: h,
            distortion: [0.0; 5],
        }
    }

    /// A square `side` mm across, `z` mm in front of the camera, facing it: two triangles.
    fn square(side: f32, z: f32) -> Mesh {
        let s = side / 2.0;
        Mesh {
            positions: vec![[-s, -s, z], [s, -s, z], [s, s, z], [-s, s, z]],
            normals: vec![[0.0, 0.0, -1.0]; 4],
            colours: vec![[200, 0, 0], [200, 0, 0], [0, 0, 200], [0, 0, 200]],
            indices: vec![0, 1, 2, 0, 2, 3],
            texture: None,
        }
    }

    #[test]
    fn a_textured_square_facing_the_camera_shows_its_atlas_texel_for_pixel() {
        // 8x8 atlas of distinct texels over a square that fills 8x8 pixels exactly:
        // 8 mm at 100 mm with f = 100 px covers 8 pixels; pixel centres land on texel centres.
        let (n, f, z) = (8u32, 100.0, 100.0f32);
        let rgb: Vec<u8> = (0..n * n * 3).map(|i| ((i * 37) % 251) as u8).collect();
        let png = {
            let mut bytes = Vec::new();
            image::RgbImage::from_raw(n, n, rgb.clone())
                .expect("8x8")
                .write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
                .expect("png");
            bytes
        };
        let tex = Texture::decode(&png).expect("decodes");
        let mut mesh = square(8.0, z);
        mesh.texture = Some(Box::new(ChunkTexture {
            source: vec![0, 1, 2, 3],
            uvs: vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
            indices: vec![0, 1, 2, 0, 2, 3],
            plain_source: vec![],
            plain_indices: vec![],
            image: png,
            format: AtlasFormat::Png,
            width: n,
            height: n,
        }));
        // A camera whose 8x8 centre pixels fall on the square's texel centres: image 16x16.
        let k = pinhole(16, 16, f);
        let r = render(&[(&mesh, Some(&tex))], &k, &Isometry3::identity());
        // Pixel (4 + i, 4 + j) has centre at x = (i - 3.5) mm, the centre of texel i.
        for j in 0..n as usize {
            for i in 0..n as usize {
                let p = (j + 4) * 16 + (i + 4);
                assert!(r.covered(p) && r.textured[p], "pixel ({i}, {j}) drawn from the atlas");
                assert!((r.depth_mm[p] - z).abs() < 1e-3);
                for c in 0..3 {
                    let want = f32::from(rgb[(j * n as usize + i) * 3 + c]);
                    assert!((r.rgb[p * 3 + c] - want).abs() < 0.02, "pixel ({i}, {j}) channel {c}");
                }
            }
        }
        // Outside the square nothing is drawn.
        assert!(!r.covered(0) && !r.covered(16 * 16 - 1));
    }

    #[test]
    fn the_nearer_surface_wins_and_colours_interpolate_between_vertices() {
        let k = pinhole(32, 32, 50.0);
        let far = square(40.0, 80.0);
        let mut near = square(4.0, 20.0);
        near.colours = vec![[0, 255, 0]; 4];
        let r = render(&[(&near, None), (&far, None)], &k, &Isometry3::identity());
        let centre = 16 * 32 + 16;
        assert!((r.depth_mm[centre] - 20.0).abs() < 1e-3);
        assert_eq!(r.rgb[centre * 3 + 1], 255.0);
        // On the far square, red at the top (y < 0) fades to blue at the bottom.
        let (top, bottom) = (5 * 32 + 16, 26 * 32 + 16);
        assert!(r.covered(top) && r.covered(bottom));
        assert!(r.rgb[top * 3] > r.rgb[bottom * 3] && r.rgb[bottom * 3 + 2] > r.rgb[top * 3 + 2]);
        assert!(!r.textured[top]);
        // Behind the camera: nothing.
        let behind = square(40.0, -80.0);
        let r = render(&[(&behind, None)], &k, &Isometry3::identity());
        assert!(!r.covered(centre));
    }
}
