//! Feedback while one forward pass runs long (large N): the elapsed time on one terminal
//! line, redrawn every second, erased when the pass ends. Nothing is written for passes
//! that end within the first seconds, or when stderr is not a terminal (the caller checks).

use std::io::Write;
use std::sync::mpsc::{self, RecvTimeoutError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long a pass runs before the line appears.
const QUIET_FOR: Duration = Duration::from_secs(2);
/// How often the line is redrawn.
const EVERY: Duration = Duration::from_secs(1);

/// Draws `label, N s elapsed` until dropped.
pub struct Ticker {
    stop: Option<mpsc::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl Ticker {
    /// A ticker on stderr.
    pub fn on_stderr(label: String) -> Self {
        Self::start(label, std::io::stderr(), QUIET_FOR, EVERY)
    }

    /// A ticker on any writer, silent for `quiet_for`, then redrawn every `every`.
    pub fn start(
        label: String,
        mut out: impl Write + Send + 'static,
        quiet_for: Duration,
        every: Duration,
    ) -> Self {
        let (stop, stopped) = mpsc::channel::<()>();
        let thread = std::thread::spawn(move || {
            let start = Instant::now();
            let mut shown = false;
            let mut wait = quiet_for;
            // A message or a dropped sender both end the pass.
            while let Err(RecvTimeoutError::Timeout) = stopped.recv_timeout(wait) {
                let _ = write!(
                    out,
                    "\r{label}: running, {} s elapsed\x1b[K",
                    start.elapsed().as_secs()
                );
                let _ = out.flush();
                shown = true;
                wait = every;
            }
            if shown {
                let _ = write!(out, "\r\x1b[K");
                let _ = out.flush();
            }
        });
        Self {
            stop: Some(stop),
            thread: Some(thread),
        }
    }
}

impl Drop for Ticker {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    #[derive(Clone, Default)]
    struct Shared(Arc<Mutex<Vec<u8>>>);

    impl Write for Shared {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    fn text(s: &Shared) -> String {
        String::from_utf8(s.0.lock().unwrap().clone()).unwrap()
    }

    #[test]
    fn a_long_pass_shows_elapsed_time_then_erases_it() {
        let out = Shared::default();
        let t = Ticker::start(
            "pairs.npy: 1 x 200000 correspondences".into(),
            out.clone(),
            Duration::from_millis(20),
            Duration::from_millis(20),
        );
        std::thread::sleep(Duration::from_millis(200));
        drop(t);
        let s = text(&out);
        assert!(
            s.starts_with("\rpairs.npy: 1 x 200000 correspondences: running, 0 s elapsed\x1b[K"),
            "{s:?}"
        );
        assert!(s.matches("running").count() >= 2, "redrawn: {s:?}");
        assert!(s.ends_with("\r\x1b[K"), "erased at the end: {s:?}");
    }

    #[test]
    fn a_short_pass_writes_nothing() {
        let out = Shared::default();
        let t = Ticker::start(
            "x".into(),
            out.clone(),
            Duration::from_secs(5),
            Duration::from_secs(1),
        );
        drop(t);
        assert_eq!(text(&out), "");
    }
}
