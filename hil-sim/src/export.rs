//! Writes a simulated sequence to disk in formats OpenCV, Open3D and COLMAP read directly.
//!
//! ```text
//! OUT/
//!   rgb/000000.png        8-bit RGB frames (with sensor noise)
//!   depth/000000.png      16-bit depth, unit 0.1 mm (value / 10000 = metres), 0 = no surface
//!   mask/000000.png       8-bit tool mask, 255 on the tool
//!   hr2/000000.png        the same view at 2× (clean, no sensor noise); hr4/ likewise at 4×
//!   groundtruth.txt       TUM trajectory: t tx ty tz qx qy qz qw, world_from_camera, millimetres
//!   rgb.txt, depth.txt    TUM-style file lists (t path)
//!   intrinsics.json       fx fy cx cy width height and lens distortion for native, 2× and 4×, depth unit, fps, seed
//!   camera_o3d.json       Open3D PinholeCameraIntrinsic
//!   cameras.txt           COLMAP cameras.txt (PINHOLE)
//! ```

use crate::{RayTable, Renderer, Simulator, render_parallel};
use endo_core::frame::Intrinsics;
use image::{GrayImage, ImageBuffer, Luma, RgbImage};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Depth PNG unit: one count is this many millimetres.
pub const DEPTH_UNIT_MM: f64 = 0.1;

/// What to export.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// Output directory (created).
    pub out: PathBuf,
    /// Number of frames.
    pub frames: u64,
    /// Super-resolved views to write besides the native frames: any of 2 and 4.
    pub hr_scales: Vec<u32>,
    /// Worker threads.
    pub threads: usize,
}

/// What was written.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ExportSummary {
    /// Output directory.
    pub out: PathBuf,
    /// Frames written.
    pub frames: u64,
    /// Native intrinsics.
    pub intrinsics: Intrinsics,
    /// Scales written besides 1.
    pub hr_scales: Vec<u32>,
}

/// Errors while exporting.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// A file could not be written.
    #[error("{path}: {reason}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// An option is not allowed.
    #[error("{0}")]
    Options(String),
}

fn write_err(path: &Path, e: impl std::fmt::Display) -> ExportError {
    ExportError::Write { path: path.to_path_buf(), reason: e.to_string() }
}

fn write_text(path: &Path, text: &str) -> Result<(), ExportError> {
    std::fs::write(path, text).map_err(|e| write_err(path, e))
}

/// Exports `opts.frames` frames of `sim` to `opts.out`.
pub fn export_sequence(sim: &Simulator, opts: &ExportOptions) -> Result<ExportSummary, ExportError> {
    if let Some(bad) = opts.hr_scales.iter().find(|s| **s != 2 && **s != 4) {
        return Err(ExportError::Options(format!("HR scale {bad} is not supported; allowed: 2, 4")));
    }
    let widest = opts.hr_scales.iter().max().copied().unwrap_or(1) * sim.intrinsics().width;
    if widest as usize > crate::render::MAX_WIDTH {
        return Err(ExportError::Options(format!(
            "views {widest} pixels wide are not supported; the renderer's limit is {}",
            crate::render::MAX_WIDTH
        )));
    }
    let mut dirs = vec!["rgb".to_string(), "depth".into(), "mask".into()];
    dirs.extend(opts.hr_scales.iter().map(|s| format!("hr{s}")));
    for d in &dirs {
        let p = opts.out.join(d);
        std::fs::create_dir_all(&p).map_err(|e| write_err(&p, e))?;
    }
    let threads = opts.threads.max(1);
    let rays: Vec<RayTable> = opts.hr_scales.iter().map(|&s| sim.rays_at(s).into_owned()).collect();
    let next = std::sync::atomic::AtomicU64::new(0);
    let failure: std::sync::Mutex<Option<ExportError>> = std::sync::Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                loop {
                    let seq = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if seq >= opts.frames {
                        break;
                    }
                    if let Err(e) = export_frame(sim, &rays, seq, &opts.out, &opts.hr_scales) {
                        if let Ok(mut f) = failure.lock() {
                            f.get_or_insert(e);
                        }
                        next.store(opts.frames, std::sync::atomic::Ordering::Relaxed);
                        break;
                    }
                }
            });
        }
    });
    if let Some(e) = failure.into_inner().ok().flatten() {
        return Err(e);
    }
    write_metadata(sim, opts)?;
    Ok(ExportSummary {
        out: opts.out.clone(),
        frames: opts.frames,
        intrinsics: sim.intrinsics(),
        hr_scales: opts.hr_scales.clone(),
    })
}

fn export_frame(sim: &Simulator, rays: &[RayTable], seq: u64, out: &Path, hr: &[u32]) -> Result<(), ExportError> {
    let name = format!("{seq:06}.png");
    let f = sim.render_frame(seq, 1);
    let k = f.intrinsics;
    let save_rgb = |path: PathBuf, w: u32, h: u32, data: Vec<u8>| -> Result<(), ExportError> {
        let img = RgbImage::from_raw(w, h, data).ok_or_else(|| write_err(&path, "buffer size mismatch"))?;
        img.save(&path).map_err(|e| write_err(&path, e))
    };
    save_rgb(out.join("rgb").join(&name), k.width, k.height, f.rgb)?;
    let depth: Vec<u16> = f
        .depth_mm
        .iter()
        .map(|&z| (f64::from(z) / DEPTH_UNIT_MM + 0.5).clamp(0.0, f64::from(u16::MAX)) as u16)
        .collect();
    let path = out.join("depth").join(&name);
    let img: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_raw(k.width, k.height, depth).ok_or_else(|| write_err(&path, "buffer size mismatch"))?;
    img.save(&path).map_err(|e| write_err(&path, e))?;
    let path = out.join("mask").join(&name);
    let img =
        GrayImage::from_raw(k.width, k.height, f.tool_mask).ok_or_else(|| write_err(&path, "buffer size mismatch"))?;
    img.save(&path).map_err(|e| write_err(&path, e))?;
    for (k, &s) in hr.iter().enumerate() {
        let view = sim.view(seq, s);
        let (w, h) = (view.intrinsics.width, view.intrinsics.height);
        let mut rgb = vec![0u8; w as usize * h as usize * 3];
        render_parallel(&Renderer::new(sim.scene()), &view, &rays[k], &mut rgb, None, None, 1);
        save_rgb(out.join(format!("hr{s}")).join(&name), w, h, rgb)?;
    }
    Ok(())
}

fn write_metadata(sim: &Simulator, opts: &ExportOptions) -> Result<(), ExportError> {
    let k = sim.intrinsics();
    let mut traj = String::from(
        "# world_from_camera, millimetres; camera axes x right, y down, z forward\n# timestamp tx ty tz qx qy qz qw\n",
    );
    let mut rgb_list = String::from("# timestamp filename\n");
    let mut depth_list = String::from("# timestamp filename (16-bit, 0.1 mm per count)\n");
    for seq in 0..opts.frames {
        let t = sim.time_of(seq);
        let pose = sim.motion().pose(t);
        let (tr, q) = (pose.translation.vector, pose.rotation);
        traj.push_str(&format!(
            "{t:.6} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}\n",
            tr.x, tr.y, tr.z, q.i, q.j, q.k, q.w
        ));
        rgb_list.push_str(&format!("{t:.6} rgb/{seq:06}.png\n"));
        depth_list.push_str(&format!("{t:.6} depth/{seq:06}.png\n"));
    }
    write_text(&opts.out.join("groundtruth.txt"), &traj)?;
    write_text(&opts.out.join("rgb.txt"), &rgb_list)?;
    write_text(&opts.out.join("depth.txt"), &depth_list)?;
    let scaled: Vec<serde_json::Value> = std::iter::once(1)
        .chain(opts.hr_scales.iter().copied())
        .map(|s| {
            let ks = k.scaled(s);
            serde_json::json!({"scale": s, "dir": if s == 1 { "rgb".to_string() } else { format!("hr{s}") },
                "fx": ks.fx, "fy": ks.fy, "cx": ks.cx, "cy": ks.cy, "width": ks.width, "height": ks.height,
                "distortion": ks.distortion})
        })
        .collect();
    let meta = serde_json::json!({
        "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height,
        "distortion": k.distortion, "distortion_model": "OpenCV k1 k2 p1 p2 k3",
        "depth_unit_mm": DEPTH_UNIT_MM, "depth_scale_per_metre": 1000.0 / DEPTH_UNIT_MM,
        "pose_unit": "mm", "pose_convention": "world_from_camera, OpenCV axes",
        "fps": sim.fps(), "frames": opts.frames, "profile": sim.motion().profile().name(),
        "seed": sim.seed, "views": scaled,
        "hr_note": "hr2/ and hr4/ are the same views rendered at 2x and 4x, without sensor noise",
    });
    let pretty = serde_json::to_string_pretty(&meta).map_err(|e| write_err(&opts.out, e))?;
    write_text(&opts.out.join("intrinsics.json"), &pretty)?;
    let o3d = serde_json::json!({
        "width": k.width, "height": k.height,
        "intrinsic_matrix": [k.fx, 0.0, 0.0, 0.0, k.fy, 0.0, k.cx, k.cy, 1.0],
    });
    let pretty = serde_json::to_string_pretty(&o3d).map_err(|e| write_err(&opts.out, e))?;
    write_text(&opts.out.join("camera_o3d.json"), &pretty)?;
    let path = opts.out.join("cameras.txt");
    let mut f = std::fs::File::create(&path).map_err(|e| write_err(&path, e))?;
    writeln!(f, "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n1 PINHOLE {} {} {} {} {} {}", k.width, k.height, k.fx, k.fy, k.cx, k.cy)
        .map_err(|e| write_err(&path, e))?;
    Ok(())
}
