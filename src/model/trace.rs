//! The inspection path: a forward pass can record named intermediate tensors, under the
//! names of the golden manifest (`ds_0.gc.an`, `ds_1.gsg.cq`, ...), so tests compare each
//! layer and not only the end; or only the time at which each of them is ready, which is
//! a per-block profile (`gct-infer bench --profile`).

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::rc::Rc;
use std::time::{Duration, Instant};

use candle_core::{Result, Tensor};

/// The times at which named steps were ready, in order.
type Marks = Rc<RefCell<Vec<(String, Instant)>>>;

/// A recorder handed down the module tree; each module records under its own scope.
/// [`Trace::off`] records nothing and costs nothing.
#[derive(Clone, Default)]
pub struct Trace {
    sink: Option<Rc<RefCell<BTreeMap<String, Tensor>>>>,
    clock: Option<Marks>,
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
            ..Self::default()
        }
    }

    /// A trace that records when each named intermediate is ready, not its value; a batch
    /// then runs its pairs one after another.
    pub fn timing() -> Self {
        Self {
            clock: Some(Rc::new(RefCell::new(vec![(String::new(), Instant::now())]))),
            ..Self::default()
        }
    }

    /// With [`Trace::timing`]: each name in the order reached, with the time since the
    /// previous one (or since the trace was made), i.e. what computing it took.
    pub fn timings(&self) -> Vec<(String, Duration)> {
        let Some(clock) = &self.clock else {
            return Vec::new();
        };
        let marks = clock.borrow();
        marks
            .windows(2)
            .map(|w| (w[1].0.clone(), w[1].1 - w[0].1))
            .collect()
    }

    /// Notes that `scope.name` is ready (timing traces only).
    pub(crate) fn mark(&self, name: &str) {
        if let Some(clock) = &self.clock {
            clock.borrow_mut().push((self.name(name), Instant::now()));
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
            clock: self.clock.clone(),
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
        self.mark(name);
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
        } else {
            self.mark(name);
        }
        Ok(())
    }

    /// Runs `f` for each of `b` pairs. When recording, each pair records into its own
    /// sink under this scope, and every name is then stacked over the pairs (axis 0) into
    /// this trace, so the names and batch layout are those of a batched forward.
    pub(crate) fn per_pair<R, E: From<candle_core::Error>>(
        &self,
        b: usize,
        mut f: impl FnMut(usize, &Trace) -> std::result::Result<R, E>,
    ) -> std::result::Result<Vec<R>, E> {
        let Some(sink) = &self.sink else {
            return (0..b).map(|p| f(p, self)).collect();
        };
        let mut out = Vec::with_capacity(b);
        let mut parts = Vec::with_capacity(b);
        for p in 0..b {
            let tr = Trace {
                sink: Some(Rc::default()),
                clock: self.clock.clone(),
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
    pub(crate) fn per_pair_par<R: Send, E: From<candle_core::Error> + Send>(
        &self,
        b: usize,
        f: impl Fn(usize, &Trace) -> std::result::Result<R, E> + Sync,
    ) -> std::result::Result<Vec<R>, E> {
        use rayon::prelude::*;
        if self.is_on() || self.clock.is_some() || b < 2 {
            return self.per_pair(b, f);
        }
        let prefix = self.prefix.clone();
        (0..b)
            .into_par_iter()
            .map(|p| {
                let tr = Trace {
                    prefix: prefix.clone(),
                    ..Trace::default()
                };
                f(p, &tr)
            })
            .collect()
    }
}
