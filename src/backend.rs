//! The engine abstraction the [`crate::sampler`] drives: one chunk of trajectories through the
//! whole reverse chain (docs/architecture.md, "Engines"). The CPU engine and the GPU engine both implement
//! [`Backend`].

use crate::error::Result;
use crate::process::StepCoeffs;

/// The prior components as flat f32 tables, as the engines read them (normalised data space).
#[derive(Clone, Debug, PartialEq)]
pub struct PriorTable {
    /// Number of components k.
    pub k: usize,
    /// Data dimension D.
    pub dim: usize,
    /// `mu_L`, row-major `[k, D]`.
    pub means: Vec<f32>,
    /// `sigma_L`, `[k]`.
    pub sigmas: Vec<f32>,
}

/// One scene's context tokens: `ctx [M, C]` and the key padding mask `[M]` (true = real token).
#[derive(Clone, Copy, Debug)]
pub struct SceneRef<'a> {
    /// Number of tokens M.
    pub tokens: usize,
    /// The token features `ctx [M, C]`, row-major.
    pub features: &'a [f32],
    /// Key padding mask `[M]`: true is a real token.
    pub mask: &'a [bool],
}

/// What every chunk of one request shares.
#[derive(Clone, Copy, Debug)]
pub struct Job<'a> {
    /// The reverse moves, first to last (the i-th move, 1-based, draws Philox stream i).
    pub plan: &'a [StepCoeffs],
    /// The components trajectories start from and are shifted by (the unimodal method passes N(0, I)).
    pub prior: &'a PriorTable,
    /// The chain's first state is `x = start_shift mu_L + sigma_L z` (docs/method.md, "The
    /// chain's first state"): the shift fraction `m_t / mu_L = eta_t / eta_T` at the plan's first
    /// step, 1 when that step is T (trailing and linspace spacing), below 1 under `leading`.
    pub start_shift: f32,
    /// The request's seed: Philox key `[seed_lo, seed_hi]` (docs/method.md, "Determinism").
    pub seed: u64,
    /// Clamp `xhat_0` to `[-v, v]` in normalised space (docs/method.md, "The reverse move", off by default).
    pub clip_x0: Option<f32>,
    /// Classifier-free guidance scale lambda (docs/method.md, "Methods and guidance"): each step evaluates
    /// the conditional and the null-label pass as one batch of 2N rows and uses `(1 - lambda) xhat_u + lambda
    /// xhat_c` (the chunk's labels are the conditions). `None`: a single pass.
    pub cfg_scale: Option<f32>,
    /// Classifier guidance (docs/method.md, "Methods and guidance", `cg`): each guided move adds
    /// `eta Var grad_{x_t} log p(L | xhat_0)` to the reverse mean, the row's mode as L.
    pub guidance: Option<&'a crate::guidance::Guidance<'a>>,
    /// Inpainting: coordinates pinned to the chunk's global condition after the prior draw and
    /// after every move.
    pub inpaint: Option<&'a Inpaint>,
    /// How each move's network output becomes `xhat_0` (docs/method.md, "Prediction types"), one per move of
    /// `plan`; `None`: the network predicts `x_0` and its output is used as it is.
    pub to_x0: Option<&'a [crate::process::ToX0]>,
}

/// Coordinates pinned to the global condition (docs/tasks.md, "maze": start and goal inpainting):
/// `x[j] = (cond[c] - shift) / scale` for each pair, in normalised space.
#[derive(Clone, Debug, PartialEq)]
pub struct Inpaint {
    /// `(j, c)`: sample coordinate j takes condition column c.
    pub pairs: Vec<(usize, usize)>,
    /// The normaliser's shift of coordinate j, per pair.
    pub shift: Vec<f32>,
    /// The normaliser's scale of coordinate j, per pair.
    pub scale: Vec<f32>,
}

impl Inpaint {
    /// Pin the coordinates of `rows` rows of `x [rows, D]` to `cond [rows, C]`.
    pub fn apply(&self, x: &mut [f32], d: usize, cond: &[f32], c: usize, rows: usize) {
        for r in 0..rows {
            for (p, &(j, col)) in self.pairs.iter().enumerate() {
                x[r * d + j] = (cond[r * c + col] - self.shift[p]) / self.scale[p];
            }
        }
    }
}

/// A run of consecutive trajectories `first_index .. first_index + rows` of one scene.
#[derive(Clone, Copy, Debug)]
pub struct Chunk<'a> {
    /// Global index n of row 0 (row r is trajectory `first_index + r`).
    pub first_index: u64,
    /// Per row: the prior component L.
    pub modes: &'a [u32],
    /// Per row: the label for a conditional model (K = null label), if the model has labels.
    pub labels: Option<&'a [u32]>,
    /// Per row: the global condition `[rows, C]`, if the model has one.
    pub cond: Option<&'a [f32]>,
    /// The scene's context, if the model has context.
    pub context: Option<SceneRef<'a>>,
}

impl Chunk<'_> {
    /// Number of trajectories in the chunk.
    pub fn rows(&self) -> usize {
        self.modes.len()
    }
}

impl Job<'_> {
    /// Check what the job's options ask of `chunk` and of a network with data dimension `d` and
    /// `labels` labels, before any work: classifier-free guidance needs a conditional model and
    /// labels; inpainting needs a global condition wide enough for its pairs and one shift and
    /// scale per pair. Both engines call it.
    pub fn check(&self, chunk: &Chunk, d: usize, labels: Option<usize>) -> Result<()> {
        use crate::error::Error;
        if self.cfg_scale.is_some() && (chunk.labels.is_none() || labels.is_none()) {
            return Err(Error::invalid(
                "classifier-free guidance needs a conditional model (--labels K) and labels",
            ));
        }
        if let Some(ip) = self.inpaint {
            let rows = chunk.rows();
            let c = chunk.cond.map(|c| c.len() / rows.max(1)).ok_or_else(|| {
                Error::invalid("inpainting needs a global condition (cond in --context FILE)")
            })?;
            if let Some(&(j, col)) = ip.pairs.iter().find(|&&(j, col)| j >= d || col >= c) {
                return Err(Error::invalid(format!(
                    "inpainting pins x[{j}] to cond[{col}], but D = {d} and the condition has {c} columns"
                )));
            }
            if ip.shift.len() != ip.pairs.len() || ip.scale.len() != ip.pairs.len() {
                return Err(Error::invalid(format!(
                    "inpainting has {} pairs but {} shifts and {} scales",
                    ip.pairs.len(),
                    ip.shift.len(),
                    ip.scale.len()
                )));
            }
        }
        Ok(())
    }
}

/// Work counters a backend reports (docs/method.md, "Methods and guidance": every run counts network passes).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Network forward evaluations, in rows (one row through the whole network once).
    pub forward_rows: u64,
    /// Network backward (VJP) evaluations, in rows.
    pub backward_rows: u64,
}

/// An engine that runs the whole reverse chain for a chunk.
pub trait Backend: Send {
    /// A short description for stderr and JSON reports (`cpu (2 threads)`, `gpu: ADAPTER`).
    fn describe(&self) -> String;
    /// The largest chunk the engine takes at once (the sampler splits by global index).
    fn max_rows(&self) -> usize;
    /// Start from `x_T = mu_L + sigma_L z` (Philox stream 0) and run every move of the plan;
    /// write the final `x_0` in normalised space to `out [rows, D]`.
    fn run(&mut self, job: &Job, chunk: &Chunk, out: &mut [f32]) -> Result<Counters>;
    /// The CPU engine's reduced-precision GEMM (`bf16 portable`, ...), `None` for f32 and the GPU;
    /// part of a sample file's `engine` metadata, so shards of different kernels never merge.
    fn cpu_kernel(&self) -> Option<String> {
        None
    }
    /// Start collecting per-kernel device times (`--profile`); engines without timers ignore it.
    fn set_profiling(&mut self, _on: bool) {}
    /// The collected `(kernel, calls, total ms)` since profiling started, if the engine has timers.
    fn take_profile(&mut self) -> Option<Vec<(String, u64, f64)>> {
        None
    }
}
