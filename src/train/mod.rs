//! Training with the modal-coupled objective (docs/method.md, "Training").
pub mod checkpoint;
pub mod distill;
pub mod loss;
pub mod optim;
pub mod recipe;
mod step;
pub mod trainer;

pub use loss::{denoising_loss, loss_grad, loss_grad_sharded, loss_grad_sharded_with, RowLoss, Shards};
pub use trainer::{
    train, train_with, Checkpointing, Conversion, Objective, RowSampler, StateLoss, TrainConfig, TrainOutcome,
};
