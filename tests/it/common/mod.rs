//! Helpers the test modules share: running the `dmc` binary (`cli`) and the GPU tests' adapter,
//! seeds and random inputs (`gpu`).

pub mod cli;
pub mod gpu;
