//! The inspection path: a forward pass can record named intermediate tensors, under the
//! names of the golden manifest (`ds_0.gc.an`, `ds_1.gsg.cq`, ...), so tests compare each
//! layer and not only the end.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::rc::Rc;

use candle_core::Tensor;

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
}
