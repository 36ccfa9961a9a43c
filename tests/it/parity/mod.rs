//! The parity suite: every GPU kernel against the CPU engine's own op, and one body per network
//! evaluation and per sampling method run on every engine there is (`engines!`, after candle's
//! `test_device!`): the CPU engine, the GPU engine in f32 and, where the device runs f16, in f16.
//! A GPU engine is held to the CPU engine; the CPU network to itself in f64; every engine to the
//! methods' exact properties. Tolerances are `dmc::testing::tol`'s. A GPU test without an adapter
//! skips with its reason printed, and fails under CI (`CI=true`) or `DMC_REQUIRE_GPU=1`.

#[macro_use]
mod engine;

mod guided;
mod methods;
mod network;
mod network_unet;
mod ops;
mod ops_backward;
mod ops_elementwise;
mod ops_net;
mod ops_unet;
mod prediction;
mod probes;
mod tiles;
