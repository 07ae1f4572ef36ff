//! gctnet: GCT-Net inference in Rust.
pub mod error;
pub mod geometry;
pub mod io;
pub mod model;
pub mod weights;

pub use error::{DataError, Error, InputError, Result, WeightsError};
pub use model::{Config, ForwardOutput, GctNet, Trace};
pub use weights::Weights;
