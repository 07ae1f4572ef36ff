//! gctnet: GCT-Net inference in Rust.
pub mod api;
pub mod error;
pub mod geometry;
pub mod io;
pub mod model;
pub mod weights;

pub use api::{Matches, Options, PoseFrom, Precision, Pruned, Pruner};
pub use error::{DataError, Error, InputError, Result, WeightsError};
pub use model::{Config, ForwardOutput, GctNet, Trace};
pub use weights::Weights;
