//! The demonstration GCT-Net weights that `gctnet` compiles in with its
//! `bundled-weights` feature (`gctnet::Weights::bundled()`) and that `gct-infer` uses when
//! no `--weights` is given.
//!
//! A full-size GCT-Net (4.39 M parameters) trained here on synthetic two-view pairs and
//! stored in f16; README.md says how it was trained and how it scores. It is a
//! demonstration model, not the paper's: for real work, convert your own checkpoint.
#![no_std]

/// The weights file, safetensors as gctnet's converter writes it (format metadata, the
/// architecture configuration, every tensor by the checkpoint's key names).
pub static GCTNET_DEFAULT: &[u8] = include_bytes!("../gctnet-default.safetensors");
