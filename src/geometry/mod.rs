//! Two-view geometry in f64 with nalgebra: everything after the network.
//! (Placeholder while the geometry module is being written.)
