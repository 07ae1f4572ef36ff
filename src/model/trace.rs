//! The inspection path: a forward pass can record named intermediate tensors, under the
//! names of the golden manifest (`ds_0.gc.an`, `ds_1.gsg.cq`, ...), so tests compare each
//! layer and not only the end.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::rc::Rc;

use candle_core::{Result, Tensor};

use super::kernels::{Mat, Real};

/// A recorder handed down the module tree; each module records under its own scope.
/// [`Trace::off`] records nothing and costs nothing.
#[derive(Clone, Default)]
pub struct Trace {
    sink: Option<Rc<RefCell<BTreeMap<String, Tensor>>>>,
    prefix: String,
}

impl Trace {
    /// A trace that records nothing.
    pub fn off() -> Self {
        Self::default()
    }

    /// A trace that records every named intermediate.
    pub fn recording() -> Self {
        Self {
            sink: Some(Rc::default()),
            prefix: String::new(),
        }
    }

    /// Whether anything is recorded.
    pub fn is_on(&self) -> bool {
        self.sink.is_some()
    }

    /// The same recorder, one scope down (`ds_0` then `gc` records `ds_0.gc.*`).
    pub fn scope(&self, name: &str) -> Self {
        Self {
            sink: self.sink.clone(),
            prefix: self.name(name),
        }
    }

    fn name(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// Records `t` under `scope.name`.
    pub fn record(&self, name: &str, t: &Tensor) {
        if let Some(sink) = &self.sink {
            sink.borrow_mut().insert(self.name(name), t.clone());
        }
    }

    /// Everything recorded so far, by full name.
    pub fn tensors(&self) -> BTreeMap<String, Tensor> {
        self.sink
            .as_ref()
            .map(|s| s.borrow().clone())
            .unwrap_or_default()
    }

    /// Records the tensor `make` builds, building it only when recording.
    pub(crate) fn record_with(
        &self,
        name: &str,
        make: impl FnOnce() -> Result<Tensor>,
    ) -> Result<()> {
        if self.is_on() {
            self.record(name, &make()?);
        }
        Ok(())
    }

    /// Records one pair's matrix as `[1, R, C]`.
    pub(crate) fn record_mat<T: Real>(&self, name: &str, m: &Mat<T>) -> Result<()> {
        self.record_with(name, || m.to_tensor())
    }

    /// Runs `f` for each of `b` pairs. When recording, each pair records into its own
    /// sink under this scope, and every name is then stacked over the pairs (axis 0) into
    /// this trace, so the names and batch layout are those of a batched forward.
    pub(crate) fn per_pair<R>(
        &self,
        b: usize,
        mut f: impl FnMut(usize, &Trace) -> Result<R>,
    ) -> Result<Vec<R>> {
        let Some(sink) = &self.sink else {
            return (0..b).map(|p| f(p, self)).collect();
        };
        let mut out = Vec::with_capacity(b);
        let mut parts = Vec::with_capacity(b);
        for p in 0..b {
            let tr = Trace {
                sink: Some(Rc::default()),
                prefix: self.prefix.clone(),
            };
            out.push(f(p, &tr)?);
            parts.push(tr.tensors());
        }
        if let Some(first) = parts.first() {
            for name in first.keys() {
                let ts = parts
                    .iter()
                    .map(|m| m.get(name).cloned())
                    .collect::<Option<Vec<_>>>()
                    .ok_or_else(|| {
                        candle_core::Error::Msg(format!("{name} recorded for some pairs only"))
                    })?;
                sink.borrow_mut().insert(name.clone(), Tensor::cat(&ts, 0)?);
            }
        }
        Ok(out)
    }

    /// [`Trace::per_pair`], with the pairs run in parallel when nothing is recorded (a
    /// batch of pairs shares no state; each pair's kernels still split over the pool).
    pub(crate) fn per_pair_par<R: Send>(
        &self,
        b: usize,
        f: impl Fn(usize, &Trace) -> Result<R> + Sync,
    ) -> Result<Vec<R>> {
        use rayon::prelude::*;
        if self.is_on() || b < 2 {
            return self.per_pair(b, f);
        }
        let prefix = self.prefix.clone();
        (0..b)
            .into_par_iter()
            .map(|p| {
                let tr = Trace {
                    sink: None,
                    prefix: prefix.clone(),
                };
                f(p, &tr)
            })
            .collect()
    }
}
