//! OmDF-SR super-resolution in ONNX, run by tract, tile by tile, with the DAFM state carried from
//! one frame to the next.
//!
//! Contract (models/omdf_sr/export.py): inputs `lr` float32 `[1, 3, TH, TW]` (RGB in `[0, 1]`,
//! one tile) and `state_in` float32 `[1, N, C]`; outputs `hr` float32 `[1, 3, TH·s, TW·s]` and
//! `state_out` `[1, N, C]`, with `s` 2 or 4. The inputs are told apart by rank, the outputs by
//! element count. The model is checked against `MANIFEST.toml`, typed with its fixed shapes,
//! optimised once and run on a blank tile at start-up, so a wrong, missing, corrupt or
//! wrong-shape file fails then, with an error that names the file and what is wrong.
//!
//! State: every tile of a frame reads the state the previous frame left (zeros at the start);
//! the mean of the tiles' `state_out` becomes the state of the next frame
//! ([`SrNet::end_frame`]).

use crate::depth::ModelError;
use crate::manifest::{self, Verified};
use crate::{TileError, Tiler};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tract_onnx::prelude::*;

/// An OmDF-SR network ready to run on tiles.
pub struct SrNet {
    file: PathBuf,
    plan: Arc<TypedSimplePlan>,
    state: TypedSimpleState,
    tile: (usize, usize),
    scale: usize,
    state_shape: (usize, usize),
    lr_first: bool,
    hr_first: bool,
    carried: Vec<f32>,
    acc: Vec<f32>,
    tiles_in_frame: usize,
    verified: Verified,
}

impl std::fmt::Debug for SrNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SrNet")
            .field("file", &self.file)
            .field("tile", &self.tile)
            .field("scale", &self.scale)
            .field("state", &self.state_shape)
            .finish()
    }
}

fn concrete(fact: &TypedFact) -> Option<Vec<usize>> {
    fact.shape.as_concrete().map(<[usize]>::to_vec)
}

/// The tile and state shapes a model's inputs and outputs declare, checked against the
/// contract.
struct Shapes {
    lr: Vec<usize>,
    st: Vec<usize>,
    scale: usize,
    lr_first: bool,
    hr_first: bool,
}

/// Checks the contract of an OmDF-SR graph: `lr` float32 `[1, 3, TH, TW]` and `state_in`
/// `[1, N, C]` in, `hr` `[1, 3, TH·s, TW·s]` and `state_out` `[1, N, C]` out.
fn check_contract(model: &TypedModel, file: &Path) -> Result<Shapes, ModelError> {
    let parse = |e: TractError| ModelError::Parse { file: file.to_path_buf(), reason: format!("{e:#}") };
    let contract = |reason: String| ModelError::Contract { file: file.to_path_buf(), reason };
    const SHAPE: &str = "the contract is lr float32 [1, 3, TH, TW] and state_in [1, N, C] in, \
                         hr [1, 3, TH*s, TW*s] (s = 2 or 4) and state_out [1, N, C] out";
    if model.inputs.len() != 2 || model.outputs.len() != 2 {
        return Err(contract(format!(
            "has {} inputs and {} outputs; {SHAPE}",
            model.inputs.len(),
            model.outputs.len()
        )));
    }
    let mut ins = Vec::new();
    for i in 0..2 {
        let f = model.input_fact(i).map_err(parse)?;
        let shape =
            concrete(f).ok_or_else(|| contract(format!("input {i} has no fixed shape ({:?}); {SHAPE}", f.shape)))?;
        if f.datum_type != f32::datum_type() {
            return Err(contract(format!("input {i} is {:?}; {SHAPE}", f.datum_type)));
        }
        ins.push(shape);
    }
    let lr_first = ins[0].len() == 4;
    let (lr, st) = if lr_first { (&ins[0], &ins[1]) } else { (&ins[1], &ins[0]) };
    if lr.len() != 4 || lr[0] != 1 || lr[1] != 3 || lr[2] < 8 || lr[3] < 8 || lr[2] > 2048 || lr[3] > 2048 {
        return Err(contract(format!("input shapes {ins:?}; {SHAPE}")));
    }
    if st.len() != 3 || st[0] != 1 || st[1] == 0 || st[2] == 0 || st[1] * st[2] > 65_536 {
        return Err(contract(format!("input shapes {ins:?}; {SHAPE}")));
    }
    let mut outs = Vec::new();
    for i in 0..2 {
        let f = model.output_fact(i).map_err(parse)?;
        let shape = concrete(f).ok_or_else(|| contract(format!("output {i} has no fixed shape; {SHAPE}")))?;
        outs.push(shape);
    }
    let hr_first = outs[0].len() == 4;
    let (hr, so) = if hr_first { (&outs[0], &outs[1]) } else { (&outs[1], &outs[0]) };
    let scale = if hr.len() == 4 && lr[2] > 0 { hr[2] / lr[2] } else { 0 };
    if hr.len() != 4 || hr[1] != 3 || !(scale == 2 || scale == 4) || hr[2] != lr[2] * scale || hr[3] != lr[3] * scale {
        return Err(contract(format!("output shapes {outs:?} for input shapes {ins:?}; {SHAPE}")));
    }
    if so != st {
        return Err(contract(format!("state_out {so:?} differs from state_in {st:?}; {SHAPE}")));
    }
    Ok(Shapes { lr: lr.clone(), st: st.clone(), scale, lr_first, hr_first })
}

/// The two files of one OmDF-SR network, `(fp32, int8)`: `X.onnx` and `X.int8.onnx`, whichever
/// of them `file` names (a name not ending in `.onnx` is both).
pub fn precision_files(file: &Path) -> (PathBuf, PathBuf) {
    let name = file.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    if let Some(stem) = name.strip_suffix(".int8.onnx") {
        (file.with_file_name(format!("{stem}.onnx")), file.to_path_buf())
    } else if let Some(stem) = name.strip_suffix(".onnx") {
        (file.to_path_buf(), file.with_file_name(format!("{stem}.int8.onnx")))
    } else {
        (file.to_path_buf(), file.to_path_buf())
    }
}

impl SrNet {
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
        let model = tract_onnx::onnx().model_for_read(&mut bytes.as_slice()).map_err(parse)?;
        let model = model.into_typed().map_err(parse)?;
        let Shapes { lr, st, scale, lr_first, hr_first } = check_contract(&model, file)?;
        let plan: Arc<TypedSimplePlan> = model.into_optimized().map_err(parse)?.into_runnable().map_err(parse)?;
        let state = plan.spawn().map_err(parse)?;
        let n = st[1] * st[2];
        let mut net = Self {
            file: file.to_path_buf(),
            plan,
            state,
            tile: (lr[2], lr[3]),
            scale,
            state_shape: (st[1], st[2]),
            lr_first,
            hr_first,
            carried: vec![0.0; n],
            acc: vec![0.0; n],
            tiles_in_frame: 0,
            verified,
        };
        let mut out = vec![0.0; 3 * lr[2] * lr[3] * scale * scale];
        let input = vec![0.0; 3 * lr[2] * lr[3]];
        net.run_tile(&input, &mut out).map_err(|e| match e {
            ModelError::Run { file, reason } => ModelError::Contract { file, reason },
            other => other,
        })?;
        net.reset();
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

    /// Tile height and width of the input.
    pub fn tile(&self) -> (u32, u32) {
        (self.tile.0 as u32, self.tile.1 as u32)
    }

    /// The upscaling factor.
    pub fn scale(&self) -> u32 {
        self.scale as u32
    }

    /// Shape of the DAFM state (`N`, `C`).
    pub fn state_shape(&self) -> (usize, usize) {
        self.state_shape
    }

    /// The state the next frame will read.
    pub fn carried_state(&self) -> &[f32] {
        &self.carried
    }

    /// The time one tile takes (a tile of zeros, after the one the load ran); the carried state
    /// is forgotten afterwards, as after [`SrNet::reset`].
    pub fn time_tile(&mut self) -> Result<std::time::Duration, ModelError> {
        let (th, tw) = self.tile;
        let input = vec![0.0; 3 * th * tw];
        let mut out = vec![0.0; 3 * th * tw * self.scale * self.scale];
        let t0 = std::time::Instant::now();
        let r = self.run_tile(&input, &mut out);
        let took = t0.elapsed();
        self.reset();
        r.map(|()| took)
    }

    /// Forgets the previous frames (a new sequence starts).
    pub fn reset(&mut self) {
        self.carried.fill(0.0);
        self.acc.fill(0.0);
        self.tiles_in_frame = 0;
    }

    /// A fresh copy of the network (the same optimised plan, its own state), for another thread.
    pub fn try_clone(&self) -> Result<Self, ModelError> {
        let state =
            self.plan.spawn().map_err(|e| ModelError::Parse { file: self.file.clone(), reason: format!("{e:#}") })?;
        Ok(Self {
            file: self.file.clone(),
            plan: Arc::clone(&self.plan),
            state,
            tile: self.tile,
            scale: self.scale,
            state_shape: self.state_shape,
            lr_first: self.lr_first,
            hr_first: self.hr_first,
            carried: vec![0.0; self.carried.len()],
            acc: vec![0.0; self.acc.len()],
            tiles_in_frame: 0,
            verified: self.verified.clone(),
        })
    }

    /// Runs one tile: `input` planar `3 × TH × TW` in `[0, 1]`, `output` planar
    /// `3 × TH·s × TW·s`. Reads the carried state and adds this tile's new state to the frame's.
    pub fn run_tile(&mut self, input: &[f32], output: &mut [f32]) -> Result<(), ModelError> {
        let run = |reason: String| ModelError::Run { file: self.file.clone(), reason };
        let (th, tw) = self.tile;
        let s = self.scale;
        if input.len() != 3 * th * tw || output.len() != 3 * th * tw * s * s {
            return Err(run(format!("tile buffers of {} and {} values", input.len(), output.len())));
        }
        let lr = Tensor::from_shape(&[1, 3, th, tw], input).map_err(|e| run(format!("{e:#}")))?;
        let (n, c) = self.state_shape;
        let st = Tensor::from_shape(&[1, n, c], &self.carried).map_err(|e| run(format!("{e:#}")))?;
        let inputs = if self.lr_first {
            tvec!(lr.into_tvalue(), st.into_tvalue())
        } else {
            tvec!(st.into_tvalue(), lr.into_tvalue())
        };
        let out = self.state.run(inputs).map_err(|e| run(format!("{e:#}")))?;
        let (hr, so) = if self.hr_first { (&out[0], &out[1]) } else { (&out[1], &out[0]) };
        let hr = hr.to_plain_array_view::<f32>().map_err(|e| run(format!("hr is not float32: {e:#}")))?;
        let so = so.to_plain_array_view::<f32>().map_err(|e| run(format!("state_out is not float32: {e:#}")))?;
        if hr.len() != output.len() || so.len() != self.acc.len() {
            return Err(run(format!("outputs of {} and {} values", hr.len(), so.len())));
        }
        for (o, v) in output.iter_mut().zip(hr.iter()) {
            *o = *v;
        }
        for (a, v) in self.acc.iter_mut().zip(so.iter()) {
            *a += *v;
        }
        self.tiles_in_frame += 1;
        Ok(())
    }

    /// Moves the tile states `other` has gathered this frame into this network's.
    fn absorb(&mut self, other: &mut SrNet) {
        for (a, b) in self.acc.iter_mut().zip(other.acc.iter_mut()) {
            *a += *b;
            *b = 0.0;
        }
        self.tiles_in_frame += other.tiles_in_frame;
        other.tiles_in_frame = 0;
    }

    /// Ends a frame: the mean of its tiles' states becomes the state the next frame reads.
    /// Non-finite states are dropped (the next frame starts from zeros).
    pub fn end_frame(&mut self) {
        if self.tiles_in_frame > 0 {
            let k = 1.0 / self.tiles_in_frame as f32;
            let finite = self.acc.iter().all(|v| v.is_finite());
            for (c, a) in self.carried.iter_mut().zip(self.acc.iter()) {
                *c = if finite { a * k } else { 0.0 };
            }
        }
        self.acc.fill(0.0);
        self.tiles_in_frame = 0;
    }
}

/// A whole-frame super-resolver: an [`SrNet`] with a [`Tiler`] for one frame size, and
/// optionally more copies of the network so tiles run on several threads.
#[derive(Debug)]
pub struct SrFrames {
    /// The first network and its copies, one per worker thread; all carry the same state.
    nets: Vec<SrNet>,
    tiler: Option<(u32, u32, Tiler)>,
    overlap: u32,
}

impl SrFrames {
    /// Tiles overlapping by `overlap` LR pixels (at most half a tile), run on one thread.
    pub fn new(net: SrNet, overlap: u32) -> Self {
        Self { nets: vec![net], tiler: None, overlap }
    }

    /// As [`SrFrames::new`], with the tiles of each frame run on `threads` threads (at least
    /// one); each thread has its own copy of the network's run state, the optimised plan is
    /// shared. A frame's image does not depend on the number of threads (tiles are blended in
    /// a fixed order); the carried state only to float rounding (tile states are summed per
    /// thread first).
    pub fn with_threads(net: SrNet, overlap: u32, threads: usize) -> Result<Self, ModelError> {
        let mut nets = Vec::with_capacity(threads.max(1));
        for _ in 1..threads.max(1) {
            nets.push(net.try_clone()?);
        }
        nets.insert(0, net);
        Ok(Self { nets, tiler: None, overlap })
    }

    /// The number of threads that run a frame's tiles.
    pub fn threads(&self) -> usize {
        self.nets.len()
    }

    /// The network.
    pub fn net(&self) -> &SrNet {
        &self.nets[0]
    }

    /// Tile origins (x, then y, in LR pixels) of the last frame size run.
    pub fn tile_origins(&self) -> Option<(&[u32], &[u32])> {
        self.tiler.as_ref().map(|(_, _, t)| t.origins())
    }

    /// Forgets the previous frames' state (a new sequence starts).
    pub fn reset(&mut self) {
        self.nets.iter_mut().for_each(SrNet::reset);
    }

    /// Super-resolves an RGB8 frame of `w × h` into `out` (`3 · w·s · h·s` bytes). The tiler is
    /// (re)made only when the frame size changes. The mean state of all the frame's tiles, over
    /// every thread, becomes the state the next frame reads.
    pub fn run(&mut self, rgb: &[u8], w: u32, h: u32, out: &mut [u8]) -> Result<(), TileError<ModelError>> {
        let (th, tw) = self.nets[0].tile();
        let mut slot = match self.tiler.take() {
            Some(t) if (t.0, t.1) == (w, h) => t,
            _ => (w, h, Tiler::new(w, h, tw, th, self.overlap, self.nets[0].scale()).map_err(widen)?),
        };
        let mut workers: Vec<_> =
            self.nets.iter_mut().map(|net| move |i: &[f32], o: &mut [f32]| net.run_tile(i, o)).collect();
        let r = slot.2.run_parallel(rgb, out, &mut workers);
        drop(workers);
        self.tiler = Some(slot);
        let (first, rest) = self.nets.split_at_mut(1);
        for other in rest.iter_mut() {
            first[0].absorb(other);
        }
        first[0].end_frame();
        for other in rest.iter_mut() {
            other.carried.copy_from_slice(&first[0].carried);
        }
        r
    }
}

fn widen(e: TileError) -> TileError<ModelError> {
    match e {
        TileError::Geometry { width, height, tile_w, tile_h, overlap, reason } => {
            TileError::Geometry { width, height, tile_w, tile_h, overlap, reason }
        }
        TileError::Buffer { what, expected, got } => TileError::Buffer { what, expected, got },
        TileError::Model { source, .. } => match source {},
    }
}
