//! Parameter storage: the float types the engine computes in, and parameters held in
//! the network's dtype.

use std::cmp::Ordering;

use candle_core::{DType, Result, WithDType};

use super::exp::exp_f32;

/// The float types the network runs in.
pub trait Real: WithDType + std::ops::Neg<Output = Self> + std::iter::Sum {
    fn exp(self) -> Self;
    fn sqrt(self) -> Self;
    fn tanh(self) -> Self;
    fn maxv(self, other: Self) -> Self;
    fn total_order(&self, other: &Self) -> Ordering;
    fn slice(b: &Buf) -> &[Self];
    /// The slice as f32 when `Self` is f32 (the only type the bf16 products take).
    fn as_f32(s: &[Self]) -> Option<&[f32]>;
    /// The same, mutable.
    fn as_f32_mut(s: &mut [Self]) -> Option<&mut [f32]>;
    /// An f32 vector as `Self`'s when `Self` is f32 (the results of the bf16 products).
    fn from_f32s(v: Vec<f32>) -> Option<Vec<Self>>;
    /// This thread's pool of [`Scratch`] buffers (`None` while the thread shuts down).
    fn with_pool<R>(f: impl FnOnce(&mut Vec<Vec<Self>>) -> R) -> Option<R>;
}

macro_rules! real {
    ($t:ty, $variant:ident, $exp:path, $as_f32:path, $as_f32_mut:path, $from_f32s:path) => {
        impl Real for $t {
            fn from_f32s(v: Vec<f32>) -> Option<Vec<Self>> {
                $from_f32s(v)
            }
            fn as_f32(s: &[Self]) -> Option<&[f32]> {
                $as_f32(s)
            }
            fn as_f32_mut(s: &mut [Self]) -> Option<&mut [f32]> {
                $as_f32_mut(s)
            }
            #[inline(always)]
            fn exp(self) -> Self {
                $exp(self)
            }
            #[inline(always)]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn tanh(self) -> Self {
                <$t>::tanh(self)
            }
            #[inline(always)]
            fn maxv(self, other: Self) -> Self {
                <$t>::max(self, other)
            }
            #[inline(always)]
            fn total_order(&self, other: &Self) -> Ordering {
                <$t>::total_cmp(self, other)
            }
            fn with_pool<R>(f: impl FnOnce(&mut Vec<Vec<Self>>) -> R) -> Option<R> {
                thread_local! {
                    static POOL: std::cell::RefCell<Vec<Vec<$t>>> =
                        const { std::cell::RefCell::new(Vec::new()) };
                }
                POOL.try_with(|p| f(&mut p.borrow_mut())).ok()
            }
            fn slice(b: &Buf) -> &[Self] {
                match b {
                    Buf::$variant(v) => v,
                    // Every parameter is converted to the network's dtype at load, and the
                    // entry points convert inputs to it before dispatching.
                    _ => unreachable!("parameter dtype differs from the network's"),
                }
            }
        }
    };
}
fn same<T>(s: T) -> Option<T> {
    Some(s)
}
fn not_f32<T>(_: T) -> Option<&'static mut [f32]> {
    None
}
fn not_f32_ref<T>(_: T) -> Option<&'static [f32]> {
    None
}
fn not_f32_vec(_: Vec<f32>) -> Option<Vec<f64>> {
    None
}
real!(f32, F32, exp_f32, same, same, same);
real!(f64, F64, f64::exp, not_f32_ref, not_f32, not_f32_vec);

/// A parameter in the network's dtype.
#[derive(Debug, Clone)]
pub enum Buf {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl Buf {
    /// `values` (computed in f64 at load) in `dtype`.
    pub fn new(values: &[f64], dtype: DType) -> Result<Self> {
        match dtype {
            DType::F32 => Ok(Buf::F32(values.iter().map(|&v| v as f32).collect())),
            DType::F64 => Ok(Buf::F64(values.to_vec())),
            other => Err(candle_core::Error::Msg(format!(
                "the network computes in f32 or f64, not {other:?}"
            ))),
        }
    }

    pub fn dtype(&self) -> DType {
        match self {
            Buf::F32(_) => DType::F32,
            Buf::F64(_) => DType::F64,
        }
    }
}
