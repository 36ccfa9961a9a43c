//! Training with the modal-coupled objective (SPEC §1.4, issue #4).
pub mod checkpoint;
pub mod distill;
pub mod optim;
pub mod recipe;
pub mod trainer;

pub use trainer::{
    train, train_with, Checkpointing, Conversion, Objective, RowSampler, StateLoss, TrainConfig, TrainOutcome,
};
