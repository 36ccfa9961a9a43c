//! dmc — controllable trajectory generation with diffusion modal coupling.
//!
//! The method, the samplers and the determinism contract are explained in `docs/method.md`,
//! the files dmc reads and writes in `docs/formats.md`, the built-in tasks in `docs/tasks.md`,
//! the modules in `docs/architecture.md`. [`options`] holds the sampling and evaluation options
//! the command line and the Python package share; [`sampler::Sampler`] runs a
//! [`sampler::Request`] on a [`backend::Backend`].
//!
//! Sampling from the library: the toy2d model `dmc sample` runs when given no `--model`, eight
//! trajectories of its mode 0 (`NE`, the cluster around (2, 2)) on the CPU engine, in ten steps.
//!
//! ```
//! use dmc::nn::Denoiser;
//! use dmc::sampler::{CpuBackend, ModelSpec, Modes, Request, Sampler};
//!
//! let (loaded, _name) = dmc::options::load_model(None)?;
//! let model = &loaded.model;
//! let spec = ModelSpec::from_model(model)?;
//! let mut backend = CpuBackend::new(Denoiser::<f32>::new(&model.meta.arch, &model.weights)?, None)?;
//!
//! let mut request = Request::new(Modes::Counts(vec![8, 0, 0, 0]));
//! request.steps = Some(10);
//! let (mut samples, mut modes) = (Vec::new(), Vec::new());
//! let summary = Sampler::new(&spec, &mut backend).run(
//!     &request,
//!     &mut |block| {
//!         samples.extend_from_slice(block.samples);
//!         modes.extend_from_slice(block.modes);
//!         Ok(())
//!     },
//!     &mut |_done| {},
//! )?;
//!
//! assert_eq!(summary.trajectories, 8);
//! assert_eq!(samples.len(), 8 * spec.dim); // [N, D] in data units, D = 2
//! assert!(modes.iter().all(|&m| m == 0));
//! let mean_x = samples.chunks(2).map(|p| p[0]).sum::<f32>() / 8.0;
//! let mean_y = samples.chunks(2).map(|p| p[1]).sum::<f32>() / 8.0;
//! assert!(mean_x > 1.0 && mean_y > 1.0, "mode 0 lies around (2, 2): ({mean_x}, {mean_y})");
//! # Ok::<(), dmc::Error>(())
//! ```
#![warn(missing_docs)]
pub mod analytic;
pub mod backend;
pub mod bench;
pub mod data;
pub mod error;
pub mod eval;
pub mod gpu;
pub mod guidance;
pub mod limits;
pub mod merge;
pub mod model;
pub mod nn;
pub mod options;
pub mod output;
pub mod prior;
pub mod process;
pub mod rng;
pub mod sampler;
pub mod schedule;
pub mod shard;
pub mod signals;
pub mod stats;
pub mod task;
pub mod tensor;
#[doc(hidden)]
pub mod testing;
pub mod train;

pub use error::{Error, Result};
