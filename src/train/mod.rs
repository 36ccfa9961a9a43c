//! Training with the modal-coupled objective (docs/method.md, "Training").
pub mod checkpoint;
pub mod distill;
pub mod optim;
pub mod recipe;
mod step;
pub mod trainer;

pub use trainer::{
    train, train_with, Checkpointing, Conversion, Objective, RowSampler, StateLoss, TrainConfig, TrainOutcome,
};
