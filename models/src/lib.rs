//! Networks of endo-edge run with tract: monocular depth ([`depth`]), OmDF-SR super-resolution
//! with its frame-to-frame state ([`sr`]), tiled image-to-image
//! inference with seamless blending ([`Tiler`]), and checksummed model files ([`manifest`]).
//!
//! Networks exported with fixed input shapes see a frame as overlapping tiles of exactly that
//! shape. [`Tiler`] cuts an RGB8 frame into such tiles (replicating edges where the frame is
//! smaller than a tile), hands each to a model as planar `f32` in `[0, 1]` (`3 × h × w`, the ONNX
//! layout), and blends the upscaled outputs with weights that ramp across every overlap, so no
//! seam shows. All buffers are allocated when the tiler is made.
//!
//! ```
//! use models::Tiler;
//! // A "model" that upscales ×2 by repeating pixels.
//! let (w, h) = (50, 30);
//! let frame: Vec<u8> = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
//! let mut tiler = Tiler::new(w as u32, h as u32, 16, 16, 4, 2).unwrap();
//! let mut out = vec![0u8; w * h * 3 * 4];
//! tiler.run(&frame, &mut out, |input, output| {
//!     for c in 0..3 {
//!         for y in 0..32 {
//!             for x in 0..32 {
//!                 output[(c * 32 + y) * 32 + x] = input[(c * 16 + y / 2) * 16 + x / 2];
//!             }
//!         }
//!     }
//!     Ok::<(), std::convert::Infallible>(())
//! }).unwrap();
//! assert_eq!(&out[..3], &frame[..3]);
//! ```
#![forbid(unsafe_code)]

pub mod depth;
pub mod manifest;
pub mod sr;

pub use depth::{DepthNet, ModelError};

/// Runs a model load, turning a panic inside it into an error that names `file`: tract panics
/// on some malformed graphs instead of returning an error, and a model file comes from outside.
/// Nothing outlives the panic but the error (the half-built graph is dropped), hence
/// `AssertUnwindSafe`.
pub(crate) fn guarded<T>(
    file: &std::path::Path,
    load: impl FnOnce() -> Result<T, ModelError>,
) -> Result<T, ModelError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(load)).unwrap_or_else(|payload| {
        let what = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".into());
        Err(ModelError::Parse {
            file: file.to_path_buf(),
            reason: format!("the ONNX loader failed on this graph: {what}"),
        })
    })
}
pub use sr::{SrFrames, SrNet, precision_files};

/// Why tiling could not be set up or run.
#[derive(Debug, thiserror::Error)]
pub enum TileError<E: std::error::Error = std::convert::Infallible> {
    /// The tile geometry is impossible.
    #[error("tiling {width}x{height} frames with {tile_w}x{tile_h} tiles and overlap {overlap}: {reason}")]
    Geometry {
        /// Frame width.
        width: u32,
        /// Frame height.
        height: u32,
        /// Tile width.
        tile_w: u32,
        /// Tile height.
        tile_h: u32,
        /// Overlap between neighbouring tiles.
        overlap: u32,
        /// What is wrong.
        reason: &'static str,
    },
    /// A buffer has the wrong length.
    #[error("{what}: expected {expected} bytes, got {got}")]
    Buffer {
        /// Which buffer.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// The model failed on a tile.
    #[error("model failed on the tile at ({x}, {y}): {source}")]
    Model {
        /// Tile origin x.
        x: u32,
        /// Tile origin y.
        y: u32,
        /// The model's error.
        source: E,
    },
}

/// Tile origins along one axis: tiles of `tile` covering `len` with at least `overlap` shared.
fn origins(len: u32, tile: u32, overlap: u32) -> Vec<u32> {
    if len <= tile {
        return vec![0];
    }
    let step = tile - overlap;
    let n = (len - tile).div_ceil(step) + 1;
    // Spread the tiles evenly so every overlap is at least `overlap` wide.
    (0..n).map(|i| ((u64::from(i) * u64::from(len - tile)) / u64::from(n - 1)) as u32).collect()
}

/// Blending weight of position `p` in a tile starting at `start` of length `tile` on an axis of
/// `len`: ramps up over `ramp` pixels at edges shared with a neighbour, flat at the frame border.
fn weight(p: u32, start: u32, tile: u32, len: u32, ramp: f32) -> f32 {
    let local = (p - start) as f32 + 0.5;
    let mut w = 1.0f32;
    if start > 0 {
        w = w.min(local / ramp);
    }
    if start + tile < len {
        w = w.min((tile as f32 - local) / ramp);
    }
    w.clamp(1e-3, 1.0)
}

/// Cuts frames into fixed-shape tiles, runs a model on each and blends the results.
#[derive(Debug)]
pub struct Tiler {
    geo: Geometry,
    /// Input and output tile buffers, one pair per worker (more are added, once, when a run
    /// asks for more workers than before).
    bufs: Vec<(Vec<f32>, Vec<f32>)>,
    acc: Vec<f32>,
    wsum: Vec<f32>,
}

/// The fixed geometry of a [`Tiler`].
#[derive(Debug, Clone)]
struct Geometry {
    width: u32,
    height: u32,
    tile_w: u32,
    tile_h: u32,
    scale: u32,
    xs: Vec<u32>,
    ys: Vec<u32>,
    ramp: f32,
}

impl Geometry {
    fn origin(&self, tile: usize) -> (u32, u32) {
        (self.xs[tile % self.xs.len()], self.ys[tile / self.xs.len()])
    }

    /// Copies the tile at `(x0, y0)` of the RGB8 frame into planar `[0, 1]` values, replicating
    /// the frame's edge where the tile reaches past it.
    fn fill(&self, frame: &[u8], (x0, y0): (u32, u32), input: &mut [f32]) {
        let (w, h, tw, th) = (self.width, self.height, self.tile_w, self.tile_h);
        let tile_px = (tw * th) as usize;
        for ty in 0..th {
            let sy = (y0 + ty).min(h - 1);
            for tx in 0..tw {
                let sx = (x0 + tx).min(w - 1);
                let i = ((sy * w + sx) * 3) as usize;
                let t = (ty * tw + tx) as usize;
                for c in 0..3 {
                    input[c * tile_px + t] = f32::from(frame[i + c]) / 255.0;
                }
            }
        }
    }

    /// Adds a tile's planar output, weighted, into the frame's accumulators.
    fn blend(&self, (x0, y0): (u32, u32), output: &[f32], acc: &mut [f32], wsum: &mut [f32]) {
        let (w, h, tw, th, s) = (self.width, self.height, self.tile_w, self.tile_h, self.scale);
        let (ow, oh) = (w * s, h * s);
        let (otw, oth) = (tw * s, th * s);
        let out_tile_px = (otw * oth) as usize;
        // Only the part of the tile inside the frame contributes.
        let (vw, vh) = ((w - x0).min(tw) * s, (h - y0).min(th) * s);
        for oy in 0..vh {
            let gy = y0 * s + oy;
            let wy = weight(gy, y0 * s, oth, oh, self.ramp);
            for ox in 0..vw {
                let gx = x0 * s + ox;
                let wgt = wy * weight(gx, x0 * s, otw, ow, self.ramp);
                let g = (gy * ow + gx) as usize;
                let t = (oy * otw + ox) as usize;
                for c in 0..3 {
                    acc[g * 3 + c] += wgt * output[c * out_tile_px + t];
                }
                wsum[g] += wgt;
            }
        }
    }
}

/// What the workers of a parallel run share: whose turn it is to blend, and the first error.
struct Turn<E: std::error::Error> {
    next: usize,
    failed: Option<TileError<E>>,
}

impl Tiler {
    /// A tiler for `width × height` frames, `tile_w × tile_h` tiles (the model's input shape)
    /// overlapping by `overlap` pixels, and a model that upscales by `scale`.
    pub fn new(width: u32, height: u32, tile_w: u32, tile_h: u32, overlap: u32, scale: u32) -> Result<Self, TileError> {
        let geometry = |reason| TileError::Geometry { width, height, tile_w, tile_h, overlap, reason };
        if width == 0 || height == 0 || tile_w == 0 || tile_h == 0 || scale == 0 {
            return Err(geometry("sizes and scale must be positive"));
        }
        if overlap > tile_w.min(tile_h) / 2 {
            return Err(geometry("the overlap must be at most half a tile"));
        }
        let s = scale as usize;
        let tile_px = tile_w as usize * tile_h as usize;
        let out_px = width as usize * height as usize * s * s;
        Ok(Self {
            geo: Geometry {
                width,
                height,
                tile_w,
                tile_h,
                scale,
                xs: origins(width, tile_w, overlap),
                ys: origins(height, tile_h, overlap),
                ramp: (overlap.max(1) * scale) as f32,
            },
            bufs: vec![(vec![0.0; 3 * tile_px], vec![0.0; 3 * tile_px * s * s])],
            acc: vec![0.0; 3 * out_px],
            wsum: vec![0.0; out_px],
        })
    }

    /// Tile origins along x and y.
    pub fn origins(&self) -> (&[u32], &[u32]) {
        (&self.geo.xs, &self.geo.ys)
    }

    /// Number of tiles per frame.
    pub fn tiles(&self) -> usize {
        self.geo.xs.len() * self.geo.ys.len()
    }

    /// Runs `model` on every tile of the RGB8 frame `frame` (`3 × width × height` bytes) and
    /// writes the blended RGB8 result to `out` (`3 × width·scale × height·scale` bytes). The model
    /// reads planar `[0, 1]` input and writes planar output of `scale` × the tile's size.
    pub fn run<E, F>(&mut self, frame: &[u8], out: &mut [u8], model: F) -> Result<(), TileError<E>>
    where
        E: std::error::Error + Send,
        F: FnMut(&[f32], &mut [f32]) -> Result<(), E> + Send,
    {
        self.run_parallel(frame, out, &mut [model])
    }

    /// [`Tiler::run`] with one model per worker, each on its own thread (tiles are dealt out in
    /// turn: worker `k` takes tiles `k`, `k + n`, …). Tiles are blended in the same order as by
    /// one worker, so the result does not depend on the number of workers or their timing. One
    /// worker runs on the calling thread. The first model error stops every worker.
    pub fn run_parallel<E, F>(&mut self, frame: &[u8], out: &mut [u8], workers: &mut [F]) -> Result<(), TileError<E>>
    where
        E: std::error::Error + Send,
        F: FnMut(&[f32], &mut [f32]) -> Result<(), E> + Send,
    {
        let geo = &self.geo;
        let expect_in = geo.width as usize * geo.height as usize * 3;
        if frame.len() != expect_in {
            return Err(TileError::Buffer { what: "frame", expected: expect_in, got: frame.len() });
        }
        let expect_out = expect_in * (geo.scale * geo.scale) as usize;
        if out.len() != expect_out {
            return Err(TileError::Buffer { what: "output", expected: expect_out, got: out.len() });
        }
        if workers.is_empty() {
            return Err(TileError::Buffer { what: "workers", expected: 1, got: 0 });
        }
        while self.bufs.len() < workers.len() {
            let pair = self.bufs[0].clone();
            self.bufs.push(pair);
        }
        self.acc.fill(0.0);
        self.wsum.fill(0.0);
        let tiles = self.tiles();
        let n = workers.len().min(tiles);
        if n == 1 {
            let (input, output) = &mut self.bufs[0];
            for t in 0..tiles {
                let o = geo.origin(t);
                geo.fill(frame, o, input);
                workers[0](input, output).map_err(|source| TileError::Model { x: o.0, y: o.1, source })?;
                geo.blend(o, output, &mut self.acc, &mut self.wsum);
            }
        } else {
            let shared = std::sync::Mutex::new((Turn { next: 0, failed: None }, &mut self.acc, &mut self.wsum));
            let turn_changed = std::sync::Condvar::new();
            std::thread::scope(|scope| {
                for (k, (model, (input, output))) in workers.iter_mut().zip(self.bufs.iter_mut()).take(n).enumerate() {
                    let (shared, turn_changed) = (&shared, &turn_changed);
                    scope.spawn(move || {
                        for t in (k..tiles).step_by(n) {
                            let o = geo.origin(t);
                            geo.fill(frame, o, input);
                            let result = model(input, output);
                            // A poisoned lock means another worker panicked; the scope
                            // re-raises that panic, so this one just stops.
                            let Ok(mut guard) = shared.lock() else { return };
                            if let Err(source) = result {
                                guard.0.failed.get_or_insert(TileError::Model { x: o.0, y: o.1, source });
                                turn_changed.notify_all();
                                return;
                            }
                            while guard.0.next != t && guard.0.failed.is_none() {
                                guard = match turn_changed.wait(guard) {
                                    Ok(g) => g,
                                    Err(_) => return,
                                };
                            }
                            if guard.0.failed.is_some() {
                                return;
                            }
                            let (turn, acc, wsum) = &mut *guard;
                            geo.blend(o, output, acc, wsum);
                            turn.next += 1;
                            turn_changed.notify_all();
                        }
                    });
                }
            });
            let (turn, _, _) = shared.into_inner().unwrap_or_else(std::sync::PoisonError::into_inner);
            if let Some(e) = turn.failed {
                return Err(e);
            }
        }
        self.write_blended(out);
        Ok(())
    }

    /// The blended tiles, normalised by their weights, as RGB8 into `out`.
    fn write_blended(&self, out: &mut [u8]) {
        for (g, &ws) in self.wsum.iter().enumerate() {
            for c in 0..3 {
                let v = self.acc[g * 3 + c] / ws.max(1e-6);
                out[g * 3 + c] = (v * 255.0 + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_while_loading_is_an_error_naming_the_file() {
        let file = std::path::Path::new("models/odd.onnx");
        let e = guarded::<()>(file, || panic!("index out of bounds")).expect_err("the panic is caught").to_string();
        assert!(e.contains("models/odd.onnx") && e.contains("index out of bounds"), "{e}");
        assert_eq!(guarded(file, || Ok(7)).expect("no panic, no error"), 7);
    }
    use std::convert::Infallible;

    fn frame(w: usize, h: usize) -> Vec<u8> {
        (0..w * h * 3).map(|i| ((i * 37) % 256) as u8).collect()
    }

    /// Pixel repetition ×`s`: each output depends on one input pixel only.
    fn repeat(tw: usize, th: usize, s: usize) -> impl FnMut(&[f32], &mut [f32]) -> Result<(), Infallible> {
        move |input, output| {
            for c in 0..3 {
                for y in 0..th * s {
                    for x in 0..tw * s {
                        output[(c * th * s + y) * tw * s + x] = input[(c * th + y / s) * tw + x / s];
                    }
                }
            }
            Ok(())
        }
    }

    #[test]
    fn tiles_cover_the_frame_with_the_requested_overlap() {
        let xs = origins(100, 32, 8);
        assert_eq!(xs.first(), Some(&0));
        assert_eq!(xs.last(), Some(&68));
        assert!(xs.windows(2).all(|p| p[0] + 32 - p[1] >= 8), "{xs:?}");
        assert_eq!(origins(20, 32, 8), vec![0]);
    }

    #[test]
    fn tiled_output_equals_the_untiled_one_for_a_local_model() {
        let (w, h) = (70, 45);
        let f = frame(w, h);
        let mut tiled = vec![0u8; w * h * 12];
        let mut t = Tiler::new(w as u32, h as u32, 24, 16, 6, 2).expect("geometry");
        assert!(t.tiles() > 4);
        t.run(&f, &mut tiled, repeat(24, 16, 2)).expect("runs");
        let mut whole = vec![0u8; w * h * 12];
        let mut one = Tiler::new(w as u32, h as u32, w as u32, h as u32, 0, 2).expect("geometry");
        assert_eq!(one.tiles(), 1);
        one.run(&f, &mut whole, repeat(w, h, 2)).expect("runs");
        assert_eq!(tiled, whole);
    }

    /// A model whose output depends on its whole tile (a tile mean added to every pixel), so
    /// blending order and overlaps matter.
    fn nonlocal(tw: usize, th: usize, s: usize) -> impl FnMut(&[f32], &mut [f32]) -> Result<(), Infallible> + Send {
        let mut inner = repeat(tw, th, s);
        move |input, output| {
            inner(input, output)?;
            let mean = input.iter().sum::<f32>() / input.len() as f32;
            output.iter_mut().for_each(|v| *v = (*v * 0.7 + mean * 0.3).min(1.0));
            Ok(())
        }
    }

    #[test]
    fn parallel_workers_give_the_single_worker_result_exactly() {
        let (w, h) = (101, 67);
        let f = frame(w, h);
        let mut t = Tiler::new(w as u32, h as u32, 24, 16, 6, 2).expect("geometry");
        let mut one = vec![0u8; w * h * 12];
        t.run(&f, &mut one, nonlocal(24, 16, 2)).expect("runs");
        for n in [2, 3, 7, 64] {
            let mut workers: Vec<_> = (0..n).map(|_| nonlocal(24, 16, 2)).collect();
            let mut many = vec![0u8; w * h * 12];
            t.run_parallel(&f, &mut many, &mut workers).expect("runs");
            assert_eq!(one, many, "{n} workers");
        }
    }

    #[derive(Debug, thiserror::Error)]
    #[error("tile refused")]
    struct Refused;

    #[test]
    fn a_failing_worker_stops_the_run_with_its_tile() {
        let (w, h) = (64, 48);
        let f = frame(w, h);
        let mut t = Tiler::new(w as u32, h as u32, 16, 16, 4, 2).expect("geometry");
        let calls = std::sync::atomic::AtomicUsize::new(0);
        let mut workers: Vec<_> = (0..2)
            .map(|k| {
                let calls = &calls;
                move |_: &[f32], _: &mut [f32]| {
                    let c = calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    if k == 1 && c >= 2 { Err(Refused) } else { Ok(()) }
                }
            })
            .collect();
        let mut out = vec![0u8; w * h * 12];
        let e = t.run_parallel(&f, &mut out, &mut workers).expect_err("a worker fails");
        assert!(matches!(e, TileError::Model { .. }), "{e}");
        assert!(e.to_string().ends_with("tile refused"), "{e}");
        assert!(calls.load(std::sync::atomic::Ordering::SeqCst) < t.tiles(), "the run stopped early");
    }

    #[test]
    fn frames_smaller_than_a_tile_are_padded() {
        let (w, h) = (10, 7);
        let f = frame(w, h);
        let mut out = vec![0u8; w * h * 3 * 4];
        Tiler::new(w as u32, h as u32, 16, 16, 4, 2)
            .expect("geometry")
            .run(&f, &mut out, repeat(16, 16, 2))
            .expect("runs");
        assert_eq!(&out[..3], &f[..3]);
        let last_in = &f[f.len() - 3..];
        assert_eq!(&out[out.len() - 3..], last_in);
    }

    #[test]
    fn bad_geometry_and_buffers_are_named() {
        let e = Tiler::new(64, 64, 16, 16, 12, 2).expect_err("overlap too big").to_string();
        assert!(e.contains("overlap must be at most half a tile"), "{e}");
        let mut t = Tiler::new(8, 8, 8, 8, 0, 2).expect("geometry");
        let e = t.run(&[0u8; 10], &mut [0u8; 768], repeat(8, 8, 2)).expect_err("short frame").to_string();
        assert_eq!(e, "frame: expected 192 bytes, got 10");
    }
}
