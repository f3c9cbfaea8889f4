//! `endo-edge depth`: the depth network of `[depth]` (or `--model`) on a folder of frames, one
//! 16-bit PNG per frame (docs/depth-model.md, "Depth maps on disk"); with `depth.kind =
//! "shading"` in the configuration (and no `--model`), depth from the light's fall-off instead.
//!
//! Each output has the input's stem and resolution; a value is depth in units of 0.01 mm
//! (`value / 100` = millimetres, at most 655.34 mm), 0 where there is none: outside the
//! endoscope's circular field of view (found per frame as the preprocessing stage finds it, or
//! as `[preprocess.fov]` fixes it), outside `depth.min_mm`..`depth.max_mm`, or beyond the
//! format's range. The network's map (its input size, covering the whole frame) is enlarged
//! bilinearly; a pixel whose four map neighbours are not all valid is 0. The metric scale is the
//! configured one (`depth.scale_mm`, `depth.output`), as on the live path; a network's ranges
//! (`depth.output = "range"`) become z-depth through the lens of `[camera]`, and image files
//! have no lens of their own (`camera.intrinsics = "source"` keeps the range).

use anyhow::{Context, Result, bail};
use clap::Args;
use config::{Config, DepthKind, DepthOutput, FovMode};
use endo_core::image::RgbImage;
use endo_odometry::{RayCosine, ShadingDepth};
use models::DepthNet;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

/// Millimetres per count in the depth PNGs written by `endo-edge depth`.
pub const DEPTH_PNG_UNIT_MM: f64 = 0.01;

/// Arguments of `depth`.
#[derive(Args)]
pub struct DepthArgs {
    /// A folder of frames (PNG or JPEG), read in file-name order.
    #[arg(long)]
    images: PathBuf,
    /// Output folder (created): one 16-bit PNG per frame, same stem.
    #[arg(long)]
    out: PathBuf,
    /// The depth network (ONNX); default `depth.model` of the configuration. Naming one runs
    /// the network even where the configuration says `depth.kind = "shading"`.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Configuration whose `[depth]` (output kind, scale, range) and `[preprocess.fov]` apply.
    #[arg(long, default_value = "config/replay-real.toml")]
    config: PathBuf,
}

/// The frame files of `dir` (PNG, JPEG), sorted by name.
pub fn frame_files(dir: &Path, flag: &str) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("{flag} {}: cannot read the folder", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("{flag} {}: no .png, .jpg or .jpeg files", dir.display());
    }
    Ok(files)
}

/// Where depth may be reported: the whole frame, or inside a circle (centre, radius) in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FieldOfView {
    /// Every pixel.
    Whole,
    /// Pixels whose centre lies inside the circle.
    Circle {
        /// Centre x (pixel centres at `i + 0.5`).
        cx: f64,
        /// Centre y.
        cy: f64,
        /// Radius, the configured margin already taken off.
        r: f64,
    },
}

impl FieldOfView {
    fn contains(&self, x: u32, y: u32) -> bool {
        match *self {
            FieldOfView::Whole => true,
            FieldOfView::Circle { cx, cy, r } => {
                let (dx, dy) = (f64::from(x) + 0.5 - cx, f64::from(y) + 0.5 - cy);
                dx * dx + dy * dy <= r * r
            }
        }
    }
}

/// The field of view of `img` under `cfg.preprocess.fov`.
pub fn field_of_view(cfg: &Config, img: &RgbImage, points: &mut Vec<(f64, f64)>) -> FieldOfView {
    let f = &cfg.preprocess.fov;
    let circle = match f.mode {
        FovMode::Off => None,
        FovMode::Fixed => Some((f.cx, f.cy, f.radius)),
        FovMode::Auto => match endo_preprocess::detect_circle(img, f.threshold, points) {
            endo_preprocess::Detection::Found(c) => Some((c.cx, c.cy, c.r)),
            _ => None,
        },
    };
    match circle {
        Some((cx, cy, r)) if r - f.margin > 1.0 => FieldOfView::Circle { cx, cy, r: r - f.margin },
        _ => FieldOfView::Whole,
    }
}

/// The network's output in millimetres (0 where it is not a valid depth).
/// `cos` holds each value's range-to-depth cosine (`RayCosine::table`), for `output = "range"`.
pub fn to_millimetres(out: &[f32], cos: &[f32], cfg: &config::DepthConfig, mm: &mut Vec<f32>) {
    let (scale, lo, hi) = (cfg.scale_mm as f32, cfg.min_mm as f32, cfg.max_mm as f32);
    mm.clear();
    mm.extend(out.iter().enumerate().map(|(i, &o)| {
        let d = match cfg.output {
            DepthOutput::Depth => o * scale,
            DepthOutput::Range => o * scale * cos.get(i).copied().unwrap_or(1.0),
            DepthOutput::InverseDepth if o > 1e-9 => scale / o,
            DepthOutput::InverseDepth => 0.0,
        };
        if d.is_finite() && d >= lo && d <= hi { d } else { 0.0 }
    }));
}

/// The `mw × mh` map `mm` (covering the whole frame) enlarged bilinearly to `w × h` and coded
/// in 0.01 mm counts, 0 outside `fov`, where a neighbour is invalid or beyond 655.34 mm.
pub fn depth_png_values(mm: &[f32], (mw, mh): (u32, u32), (w, h): (u32, u32), fov: FieldOfView) -> Vec<u16> {
    let mut out = vec![0u16; w as usize * h as usize];
    if mw == 0 || mh == 0 || mm.len() < mw as usize * mh as usize {
        return out;
    }
    let (sx, sy) = (f64::from(mw) / f64::from(w), f64::from(mh) / f64::from(h));
    let at = |x: usize, y: usize| mm[y * mw as usize + x];
    for y in 0..h {
        let fy = ((f64::from(y) + 0.5) * sy - 0.5).clamp(0.0, f64::from(mh - 1));
        let (y0, ty) = (fy.floor() as usize, fy - fy.floor());
        let y1 = (y0 + 1).min(mh as usize - 1);
        for x in 0..w {
            if !fov.contains(x, y) {
                continue;
            }
            let fx = ((f64::from(x) + 0.5) * sx - 0.5).clamp(0.0, f64::from(mw - 1));
            let (x0, tx) = (fx.floor() as usize, fx - fx.floor());
            let x1 = (x0 + 1).min(mw as usize - 1);
            let q = [at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1)];
            if q.iter().any(|&d| d <= 0.0) {
                continue;
            }
            let top = f64::from(q[0]) * (1.0 - tx) + f64::from(q[1]) * tx;
            let bottom = f64::from(q[2]) * (1.0 - tx) + f64::from(q[3]) * tx;
            let d = (top * (1.0 - ty) + bottom * ty) / DEPTH_PNG_UNIT_MM;
            if d >= 1.0 && d < f64::from(u16::MAX) {
                out[(y * w + x) as usize] = d.round() as u16;
            }
        }
    }
    out
}

fn decode(path: &Path) -> Result<RgbImage> {
    let img = image::open(path).map_err(|e| anyhow::anyhow!("{}: not a readable image: {e}", path.display()))?;
    let rgb = img.into_rgb8();
    let (w, h) = rgb.dimensions();
    if w > config::MAX_FRAME_SIDE || h > config::MAX_FRAME_SIDE {
        bail!("{}: {w}x{h} is larger than {} pixels a side", path.display(), config::MAX_FRAME_SIDE);
    }
    let mut frame = RgbImage::with_capacity(w as usize * h as usize);
    frame.set_size(w, h).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    frame.as_bytes_mut().copy_from_slice(rgb.as_raw());
    Ok(frame)
}

/// What computes the maps.
enum Estimator {
    Net(Box<DepthNet>, Box<RayCosine>),
    Shading(Box<ShadingDepth>),
}

impl Estimator {
    /// The depth of `frame` in millimetres into `mm` (0 where none), and the map's size.
    fn run(&mut self, frame: &RgbImage, cfg: &config::DepthConfig, mm: &mut Vec<f32>) -> Result<(u32, u32)> {
        let (w, h) = (frame.width(), frame.height());
        match self {
            Self::Net(net, ray) => {
                let cos = ray.table(net.size(), (w, h));
                let out = net.run(frame.as_bytes(), w, h)?;
                to_millimetres(out, cos, cfg, mm);
                Ok(net.size())
            }
            Self::Shading(s) => {
                s.compute(frame.as_bytes(), w, h)?;
                let (lo, hi) = (cfg.min_mm as f32, cfg.max_mm as f32);
                mm.clear();
                mm.extend(s.map().iter().map(|&d| if d.is_finite() && d >= lo && d <= hi { d } else { 0.0 }));
                Ok(s.size())
            }
        }
    }
}

/// Writes one depth PNG per frame of `--images`; a frame that cannot be read is named and the
/// others are still written (exit 1 at the end).
pub fn depth(args: DepthArgs) -> Result<ExitCode> {
    let mut cfg = Config::load(&args.config)?;
    if let Some(m) = &args.model {
        cfg.depth.model = m.clone();
    }
    let files = frame_files(&args.images, "--images")?;
    let same = |a: &Path, b: &Path| matches!((a.canonicalize(), b.canonicalize()), (Ok(a), Ok(b)) if a == b);
    if same(&args.images, &args.out) {
        bail!("--out {}: is the --images folder; the depth maps would replace the frames", args.out.display());
    }
    let mut estimator = if cfg.depth.kind == DepthKind::Shading && args.model.is_none() {
        Estimator::Shading(Box::new(ShadingDepth::new(&cfg.depth).with_camera(&cfg.camera)))
    } else {
        let net = DepthNet::load(&cfg.depth.model)?;
        if *net.verified() == models::manifest::Verified::Unlisted && !cfg.models.allow_unlisted {
            bail!(
                "model file {}: not listed in a MANIFEST.toml beside it (set models.allow_unlisted = true to use it anyway)",
                cfg.depth.model.display()
            );
        }
        let cells = net.size().0 as usize * net.size().1 as usize;
        Estimator::Net(Box::new(net), Box::new(RayCosine::new(Some(cfg.camera.clone()), cells)))
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("--out {}: cannot create", args.out.display()))?;
    let (mut written, mut failed, mut ms) = (0usize, 0usize, Vec::with_capacity(files.len()));
    let (mut mm, mut points) = (Vec::new(), Vec::new());
    let mut valid_fraction = 0.0;
    for file in &files {
        let frame = match decode(file) {
            Ok(f) => f,
            Err(e) => {
                eprintln!("error: {e:#}; no depth written for it");
                failed += 1;
                continue;
            }
        };
        let (w, h) = (frame.width(), frame.height());
        let t0 = Instant::now();
        let size = estimator.run(&frame, &cfg.depth, &mut mm).with_context(|| format!("{}", file.display()))?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let fov = field_of_view(&cfg, &frame, &mut points);
        let values = depth_png_values(&mm, size, (w, h), fov);
        valid_fraction += values.iter().filter(|&&v| v > 0).count() as f64 / values.len().max(1) as f64;
        let stem = file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let path = args.out.join(format!("{stem}.png"));
        let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, values)
            .context("depth image buffer size")?;
        img.save(&path).map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", path.display()))?;
        written += 1;
    }
    ms.sort_by(f64::total_cmp);
    let median = ms.get(ms.len() / 2).copied().unwrap_or(0.0);
    let what = match &estimator {
        Estimator::Net(net, _) => format!("{} x {} network", net.size().0, net.size().1),
        Estimator::Shading(s) => format!("{} x {} shading map", s.size().0, s.size().1),
    };
    let source = match &estimator {
        Estimator::Net(..) if cfg.depth.output == DepthOutput::Range => {
            let lens = if cfg.camera.intrinsics == config::IntrinsicsSource::Source {
                "no lens for image files (camera.intrinsics = \"source\"): range along each ray, not z-depth"
            } else {
                "ranges made z-depth through the lens of [camera]"
            };
            format!("model {}; {lens}", cfg.depth.model.display())
        }
        Estimator::Net(..) => format!("model {}", cfg.depth.model.display()),
        Estimator::Shading(_) => {
            let lens = if cfg.camera.intrinsics == config::IntrinsicsSource::Source {
                "; no lens for image files (camera.intrinsics = \"source\"): range along each ray, not z-depth"
            } else {
                "; z-depth through the lens of [camera]"
            };
            format!(
                "the light's fall-off (exponent {}, blur {}{lens})",
                cfg.depth.shading_exponent, cfg.depth.shading_blur
            )
        }
    };
    println!(
        "depth: {written} maps written to {} ({what}, {median:.1} ms per frame median, {:.1}% of pixels with depth), {source}",
        args.out.display(),
        100.0 * valid_fraction / written.max(1) as f64,
    );
    if failed > 0 {
        eprintln!("error: {failed} of {} frames could not be read (named above)", files.len());
        return Ok(ExitCode::from(1));
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_are_enlarged_masked_and_coded_in_hundredths_of_a_millimetre() {
        // A 4 × 2 map of 50 mm with one hole, to 8 × 4 pixels.
        let mut mm = vec![50.0f32; 8];
        let v = depth_png_values(&mm, (4, 2), (8, 4), FieldOfView::Whole);
        assert_eq!(v.len(), 32);
        assert!(v.iter().all(|&d| d == 5000), "{v:?}");
        mm[0] = 0.0;
        let v = depth_png_values(&mm, (4, 2), (8, 4), FieldOfView::Whole);
        assert_eq!(v[0], 0, "next to the hole");
        assert_eq!(v[7], 5000, "far from it");
        let circle = FieldOfView::Circle { cx: 4.0, cy: 2.0, r: 1.5 };
        let v = depth_png_values(&[50.0; 8], (4, 2), (8, 4), circle);
        assert_eq!(v[2 * 8 + 3], 5000, "inside the circle");
        assert_eq!(v[0], 0, "outside the circle");
        // Beyond the format's 655.34 mm: none.
        let v = depth_png_values(&[700.0; 8], (4, 2), (8, 4), FieldOfView::Whole);
        assert!(v.iter().all(|&d| d == 0));
    }

    #[test]
    fn the_configured_output_kind_scale_and_range_apply() {
        let mut cfg = config::DepthConfig { scale_mm: 100.0, min_mm: 5.0, max_mm: 300.0, ..Default::default() };
        let mut mm = Vec::new();
        to_millimetres(&[0.5, 0.01, 4.0, f32::NAN], &[], &cfg, &mut mm);
        assert_eq!(mm, [50.0, 0.0, 0.0, 0.0]);
        cfg.output = DepthOutput::InverseDepth;
        to_millimetres(&[2.0, 0.0, -1.0], &[], &cfg, &mut mm);
        assert_eq!(mm, [50.0, 0.0, 0.0]);
        // A range along a ray at 60 degrees to the axis is half as deep.
        cfg.output = DepthOutput::Range;
        to_millimetres(&[1.0, 1.0], &[1.0, 0.5], &cfg, &mut mm);
        assert_eq!(mm, [100.0, 50.0]);
    }
}
