//! Model files (SPEC §2): weights, prior and normaliser tensors, `dmc` metadata.
