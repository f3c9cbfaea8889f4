//! `endo-edge sr-eval`: super-resolution quality of a network against bicubic and Lanczos, on
//! a folder of images or on simulated frames, measured as in the SR literature: each HR image is
//! downscaled by the scale (bicubic, antialiased), enlarged back by each method, and compared on
//! the Y channel (BT.601) with a border of `scale` pixels cropped.

use crate::image_quality::{psnr_y, ssim_y};
use anyhow::{Context, Result, bail};
use clap::Args;
use image::imageops::FilterType;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `sr-eval`.
#[derive(Args)]
pub struct SrEvalArgs {
    /// The OmDF-SR network (ONNX).
    #[arg(long)]
    model: PathBuf,
    /// A folder of HR images (PNG or JPEG) to downscale and super-resolve.
    #[arg(long, conflicts_with = "sim", required_unless_present = "sim")]
    images: Option<PathBuf>,
    /// This many simulated frames instead: the simulator's noise-free view at `scale` × the
    /// configured size is the HR image.
    #[arg(long)]
    sim: Option<u32>,
    /// Upscaling factor; must be the network's.
    #[arg(long, default_value_t = 2)]
    scale: u32,
    /// Simulator seed for `--sim` (the shipped networks were trained on seed 101).
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Simulator motion profile for `--sim`.
    #[arg(long, default_value = "slow-survey")]
    profile: config::MotionProfile,
    /// Configuration whose `[source]` size and `[sim]` settings are used with `--sim`.
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// Tile overlap in LR pixels.
    #[arg(long, default_value_t = 8)]
    overlap: u32,
    /// Threads that run the tiles (1 to 16); the result does not depend on it.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=16))]
    threads: u32,
    /// Print the means as one JSON object, as the last line.
    #[arg(long)]
    json: bool,
}

fn resize(rgb: &[u8], w: u32, h: u32, nw: u32, nh: u32, filter: FilterType) -> Result<Vec<u8>> {
    let img = image::RgbImage::from_raw(w, h, rgb.to_vec()).context("image buffer size")?;
    Ok(image::imageops::resize(&img, nw, nh, filter).into_raw())
}

#[derive(Debug, Default, Clone, serde::Serialize)]
struct Row {
    name: String,
    bicubic_psnr: f64,
    lanczos_psnr: f64,
    model_psnr: f64,
    bicubic_ssim: f64,
    lanczos_ssim: f64,
    model_ssim: f64,
    model_ms: f64,
}

/// An HR image: name, width, height, RGB8 bytes.
type HrImage = (String, u32, u32, Vec<u8>);

fn hr_images(args: &SrEvalArgs) -> Result<Vec<HrImage>> {
    if let Some(dir) = &args.images {
        let files = crate::depth::frame_files(dir, "--images")?;
        let mut out = Vec::new();
        for f in files {
            let img = image::open(&f).with_context(|| format!("{}: cannot decode", f.display()))?.to_rgb8();
            let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            out.push((name, img.width(), img.height(), img.into_raw()));
        }
        return Ok(out);
    }
    let n = args.sim.unwrap_or(0);
    if n == 0 || n > 10_000 {
        bail!("--sim {n}: must be 1 to 10000 frames");
    }
    let mut cfg = config::Config::load(&args.config)?;
    cfg.sim.seed = args.seed;
    cfg.sim.profile = args.profile;
    let sim = hil_sim::Simulator::new(&cfg.sim, cfg.source.width, cfg.source.height, cfg.source.fps);
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    // Frames spread over the first ten seconds of the motion.
    let step = ((10.0 * cfg.source.fps) as u64 / u64::from(n)).max(1);
    Ok((0..u64::from(n))
        .map(|i| {
            let f = sim.render_frame_threads(i * step, args.scale, threads);
            (format!("sim seed {} frame {}", args.seed, i * step), f.intrinsics.width, f.intrinsics.height, f.rgb)
        })
        .collect())
}

/// One HR image through the three methods: cropped to a multiple of `s`, downscaled, enlarged
/// back by bicubic, Lanczos and the network, each compared with the HR image on Y.
fn measure(sr: &mut models::SrFrames, s: u32, (name, fw, fh, rgb): HrImage) -> Result<Row> {
    let (w, h) = (fw / s * s, fh / s * s);
    if w < 2 * s || h < 2 * s {
        bail!("{name}: {fw}x{fh} is too small for x{s}");
    }
    let full = image::RgbImage::from_raw(fw, fh, rgb).context("image buffer size")?;
    let hr = image::imageops::crop_imm(&full, 0, 0, w, h).to_image().into_raw();
    let (lw, lh) = (w / s, h / s);
    let lr = resize(&hr, w, h, lw, lh, FilterType::CatmullRom)?;
    let bic = resize(&lr, lw, lh, w, h, FilterType::CatmullRom)?;
    let lan = resize(&lr, lw, lh, w, h, FilterType::Lanczos3)?;
    let mut out = vec![0u8; hr.len()];
    sr.reset();
    let t = Instant::now();
    sr.run(&lr, lw, lh, &mut out).with_context(|| format!("{name}: super-resolution failed"))?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let (wu, hu, b) = (w as usize, h as usize, s as usize);
    Ok(Row {
        name,
        bicubic_psnr: psnr_y(&bic, &hr, wu, hu, b),
        lanczos_psnr: psnr_y(&lan, &hr, wu, hu, b),
        model_psnr: psnr_y(&out, &hr, wu, hu, b),
        bicubic_ssim: ssim_y(&bic, &hr, wu, hu, b),
        lanczos_ssim: ssim_y(&lan, &hr, wu, hu, b),
        model_ssim: ssim_y(&out, &hr, wu, hu, b),
        model_ms: ms,
    })
}

impl std::fmt::Display for Row {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:<28} {:>6.2} dB {:>6.2} dB {:>6.2} dB {:>8.4} {:>8.4} {:>8.4} {:>9.1}",
            self.name,
            self.bicubic_psnr,
            self.lanczos_psnr,
            self.model_psnr,
            self.bicubic_ssim,
            self.lanczos_ssim,
            self.model_ssim,
            self.model_ms
        )
    }
}

/// The mean of every figure over `rows`.
fn mean_row(rows: &[Row]) -> Row {
    let n = rows.len() as f64;
    let mean = |f: &dyn Fn(&Row) -> f64| rows.iter().map(f).sum::<f64>() / n;
    Row {
        name: "mean".into(),
        bicubic_psnr: mean(&|r| r.bicubic_psnr),
        lanczos_psnr: mean(&|r| r.lanczos_psnr),
        model_psnr: mean(&|r| r.model_psnr),
        bicubic_ssim: mean(&|r| r.bicubic_ssim),
        lanczos_ssim: mean(&|r| r.lanczos_ssim),
        model_ssim: mean(&|r| r.model_ssim),
        model_ms: mean(&|r| r.model_ms),
    }
}

/// Runs the evaluation and prints the figures.
pub fn sr_eval(args: SrEvalArgs) -> Result<std::process::ExitCode> {
    let net = models::SrNet::load(&args.model)?;
    if net.scale() != args.scale {
        bail!("--model {} upscales x{}, not x{} (--scale)", args.model.display(), net.scale(), args.scale);
    }
    let tile = net.tile();
    let mut sr = models::SrFrames::with_threads(net, args.overlap, args.threads as usize)?;
    let s = args.scale;
    let images = hr_images(&args)?;
    let mut rows = Vec::new();
    println!(
        "{:<28} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>9}",
        "image", "bicubic", "lanczos", "model", "SSIM bic", "lanczos", "model", "model ms"
    );
    for image in images {
        let r = measure(&mut sr, s, image)?;
        println!("{r}");
        rows.push(r);
    }
    let m = mean_row(&rows);
    println!("{m}");
    println!(
        "model {} (x{s}, tiles {}x{}, overlap {}): {:+.2} dB PSNR-Y over bicubic, {:+.2} dB over Lanczos, on {} images",
        Path::new(&args.model).display(),
        tile.1,
        tile.0,
        args.overlap,
        m.model_psnr - m.bicubic_psnr,
        m.model_psnr - m.lanczos_psnr,
        rows.len()
    );
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "model": args.model.display().to_string(),
                "scale": s,
                "images": rows.len(),
                "bicubic_psnr": m.bicubic_psnr,
                "lanczos_psnr": m.lanczos_psnr,
                "model_psnr": m.model_psnr,
                "psnr_gain_db": m.model_psnr - m.bicubic_psnr,
                "bicubic_ssim": m.bicubic_ssim,
                "lanczos_ssim": m.lanczos_ssim,
                "model_ssim": m.model_ssim,
                "model_ms_mean": m.model_ms,
                "per_image": rows,
            })
        );
    }
    Ok(std::process::ExitCode::SUCCESS)
}
