//! A monocular depth network in ONNX, run by tract.
//!
//! Contract (docs/depth-model.md): one input of fixed shape `[1, 3, H, W]`, float32 RGB in
//! `[0, 1]`, the whole frame area-averaged to `W × H`; one output with `H × W` elements
//! (`[1, 1, H, W]` or `[1, H, W]`), depth or inverse depth in some unit that the configuration
//! converts to millimetres. The model is loaded, checked against `MANIFEST.toml`, typed with its
//! fixed input shape, optimised and run once on a blank frame at start-up, so a wrong, missing or
//! corrupt file fails then, with an error that names it.

use crate::manifest::{self, ManifestError, Verified};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tract_onnx::prelude::*;

/// Why a model could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The file could not be read.
    #[error("model file {file}: cannot read: {source}")]
    Read {
        /// The model file.
        file: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The checksum check failed.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// The file is not a loadable ONNX graph.
    #[error("model file {file}: not a usable ONNX model: {reason}")]
    Parse {
        /// The model file.
        file: PathBuf,
        /// tract's explanation.
        reason: String,
    },
    /// The graph's inputs or outputs break the contract.
    #[error("model file {file}: {reason}")]
    Contract {
        /// The model file.
        file: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Inference failed on a frame.
    #[error("model file {file}: inference failed: {reason}")]
    Run {
        /// The model file.
        file: PathBuf,
        /// tract's explanation.
        reason: String,
    },
}

/// A depth network ready to run, with its input and output buffers.
pub struct DepthNet {
    file: PathBuf,
    state: TypedSimpleState,
    width: usize,
    height: usize,
    input: Vec<f32>,
    output: Vec<f32>,
    columns: Vec<(u32, u32)>,
    verified: Verified,
}

impl std::fmt::Debug for DepthNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DepthNet").field("file", &self.file).field("input", &(self.width, self.height)).finish()
    }
}

impl DepthNet {
    /// Loads, verifies, optimises and test-runs the model in `file`.
    pub fn load(file: &Path) -> Result<Self, ModelError> {
        crate::guarded(file, || Self::load_unguarded(file))
    }

    fn load_unguarded(file: &Path) -> Result<Self, ModelError> {
        let bytes = std::fs::read(file).map_err(|source| ModelError::Read { file: file.to_path_buf(), source })?;
        let verified = manifest::verify(file, &bytes)?;
        if verified == Verified::Unlisted {
            tracing::warn!("model file {} is not listed in a MANIFEST.toml; loading it unverified", file.display());
        }
        let parse = |e: TractError| ModelError::Parse { file: file.to_path_buf(), reason: format!("{e:#}") };
        let contract = |reason: String| ModelError::Contract { file: file.to_path_buf(), reason };
        let model = tract_onnx::onnx().model_for_read(&mut bytes.as_slice()).map_err(parse)?;
        let model = model.into_typed().map_err(parse)?;
        if model.inputs.len() != 1 || model.outputs.is_empty() {
            return Err(contract(format!(
                "has {} inputs and {} outputs; a depth model has one input and one output",
                model.inputs.len(),
                model.outputs.len()
            )));
        }
        let fact = model.input_fact(0).map_err(parse)?.clone();
        let shape: Vec<usize> =
            fact.shape.as_concrete().map(<[usize]>::to_vec).ok_or_else(|| {
                contract(format!("input shape {:?} is not fixed; export it as [1, 3, H, W]", fact.shape))
            })?;
        if fact.datum_type != f32::datum_type()
            || shape.len() != 4
            || shape[0] != 1
            || shape[1] != 3
            || shape[2] < 8
            || shape[3] < 8
        {
            return Err(contract(format!(
                "input is {:?} {:?}; the contract is float32 [1, 3, H, W] with H, W >= 8",
                fact.datum_type, shape
            )));
        }
        let (height, width) = (shape[2], shape[3]);
        if height > 4096 || width > 4096 {
            return Err(contract(format!("input is {height}x{width}; at most 4096x4096 is accepted")));
        }
        let plan: Arc<TypedSimplePlan> = model.into_optimized().map_err(parse)?.into_runnable().map_err(parse)?;
        let state = plan.spawn().map_err(parse)?;
        let mut net = Self {
            file: file.to_path_buf(),
            state,
            width,
            height,
            input: vec![0.0; 3 * width * height],
            output: vec![0.0; width * height],
            columns: Vec::with_capacity(width),
            verified,
        };
        // A first run proves the output has the promised size and warms tract's buffers.
        net.infer().map_err(|e| match e {
            ModelError::Run { file, reason } => ModelError::Contract { file, reason },
            other => other,
        })?;
        Ok(net)
    }

    /// The model file.
    pub fn file(&self) -> &Path {
        &self.file
    }

    /// How the file was checked against the manifest.
    pub fn verified(&self) -> &Verified {
        &self.verified
    }

    /// Width and height of the network's input and output.
    pub fn size(&self) -> (u32, u32) {
        (self.width as u32, self.height as u32)
    }

    fn infer(&mut self) -> Result<(), ModelError> {
        let run = |reason: String| ModelError::Run { file: self.file.clone(), reason };
        let input =
            Tensor::from_shape(&[1, 3, self.height, self.width], &self.input).map_err(|e| run(format!("{e:#}")))?;
        let out = self.state.run(tvec!(input.into_tvalue())).map_err(|e| run(format!("{e:#}")))?;
        let t = out.first().ok_or_else(|| run("no output".into()))?;
        let view = t.to_plain_array_view::<f32>().map_err(|e| run(format!("output is not float32: {e:#}")))?;
        if view.len() != self.output.len() {
            return Err(run(format!(
                "output has shape {:?}; the contract is {} x {} values ([1, 1, H, W])",
                view.shape(),
                self.height,
                self.width
            )));
        }
        for (o, v) in self.output.iter_mut().zip(view.iter()) {
            *o = *v;
        }
        Ok(())
    }

    /// Runs the network on an RGB8 frame of `w × h` pixels (row-major, 3 bytes per pixel),
    /// area-averaged to the input size, and returns the output map (row-major, `size()`).
    pub fn run(&mut self, rgb: &[u8], w: u32, h: u32) -> Result<&[f32], ModelError> {
        let (w, h) = (w as usize, h as usize);
        if w == 0 || h == 0 || rgb.len() < w * h * 3 {
            return Err(ModelError::Run {
                file: self.file.clone(),
                reason: format!("frame of {w}x{h} pixels with {} bytes", rgb.len()),
            });
        }
        let (nw, nh) = (self.width, self.height);
        self.columns.clear();
        for ox in 0..nw {
            let x0 = ox * w / nw;
            let x1 = ((ox + 1) * w / nw).max(x0 + 1).min(w);
            self.columns.push((x0 as u32, x1 as u32));
        }
        let plane = nw * nh;
        let input = &mut self.input;
        for oy in 0..nh {
            let y0 = oy * h / nh;
            let y1 = ((oy + 1) * h / nh).max(y0 + 1).min(h);
            for (ox, &(x0, x1)) in self.columns.iter().enumerate() {
                let mut s = [0u32; 3];
                for y in y0..y1 {
                    let row = &rgb[(y * w + x0 as usize) * 3..(y * w + x1 as usize) * 3];
                    for px in row.chunks_exact(3) {
                        s[0] += u32::from(px[0]);
                        s[1] += u32::from(px[1]);
                        s[2] += u32::from(px[2]);
                    }
                }
                let n = ((y1 - y0) * (x1 - x0) as usize) as f32 * 255.0;
                for c in 0..3 {
                    input[c * plane + oy * nw + ox] = s[c] as f32 / n;
                }
            }
        }
        self.infer()?;
        Ok(&self.output)
    }

    /// The output of the last run.
    pub fn output(&self) -> &[f32] {
        &self.output
    }
}
