//! The fit workers: `workers` threads taking streams with queued work in turn.
//!
//! A stream with work is queued once (its `busy` flag says so); a worker takes the stream at
//! the head, runs its whole queue ([`StreamShared::run_batch`]) and, if more work arrived
//! meanwhile, puts it back at the tail, so that streams take turns. Under load the workers
//! never sleep: a sample costs one queue push, not a task spawn, a semaphore and a hop to the
//! blocking pool.

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use tracing::error;

use super::sink::Sink;
use super::stream::{lock, StreamShared};

/// How often [`FitPool::wait_idle`] looks whether the work is done.
const IDLE_POLL: Duration = Duration::from_millis(2);

/// The queue of streams with work, shared by the receiver and the workers.
#[derive(Default)]
struct RunQueue {
    queue: Mutex<RunQueueState>,
    wake: Condvar,
    /// Streams queued or running (each counted once, until its work queue is empty).
    busy: AtomicUsize,
}

#[derive(Default)]
struct RunQueueState {
    streams: VecDeque<Arc<StreamShared>>,
    closed: bool,
}

impl RunQueue {
    fn push(&self, stream: Arc<StreamShared>) {
        lock(&self.queue).streams.push_back(stream);
        self.wake.notify_one();
    }

    /// The next stream to run, or `None` once closed and empty.
    fn pop(&self) -> Option<Arc<StreamShared>> {
        let mut q = lock(&self.queue);
        loop {
            if let Some(s) = q.streams.pop_front() {
                return Some(s);
            }
            if q.closed {
                return None;
            }
            q = self.wake.wait(q).unwrap_or_else(|p| p.into_inner());
        }
    }
}

/// A fixed pool of fit worker threads; they stop once it is closed (or dropped) and the
/// queue is empty.
pub(crate) struct FitPool {
    ready: Arc<RunQueue>,
    /// Set by [`FitPool::abort`]: the workers drop the queued work.
    abort: Arc<AtomicBool>,
}

impl FitPool {
    /// Starts `workers` (≥ 1) threads publishing through `sink`.
    pub fn start(workers: usize, sink: Arc<dyn Sink>) -> Result<FitPool> {
        let ready = Arc::new(RunQueue::default());
        let abort = Arc::new(AtomicBool::new(false));
        let pool = FitPool {
            ready: ready.clone(),
            abort: abort.clone(),
        };
        for i in 0..workers.max(1) {
            let (ready, sink, abort) = (ready.clone(), sink.clone(), abort.clone());
            // Detached: a worker still in a fit at shutdown is left to finish on its own.
            std::thread::Builder::new()
                .name(format!("kfml-fit-{i}"))
                .spawn(move || work(&ready, &*sink, &abort))
                .context("cannot start a fit worker thread")?;
        }
        Ok(pool)
    }

    /// Queues a stream whose `busy` flag the caller just set.
    pub fn submit(&self, stream: Arc<StreamShared>) {
        self.ready.busy.fetch_add(1, Ordering::AcqRel);
        self.ready.push(stream);
    }

    /// Streams queued or running.
    pub fn busy(&self) -> usize {
        self.ready.busy.load(Ordering::Acquire)
    }

    /// Waits until no stream has work, at most `limit`; whether that happened.
    pub async fn wait_idle(&self, limit: Duration) -> bool {
        let deadline = Instant::now() + limit;
        loop {
            if self.busy() == 0 {
                return true;
            }
            if Instant::now() >= deadline {
                return false;
            }
            tokio::time::sleep(IDLE_POLL).await;
        }
    }

    /// From now on the workers drop the queued measurements (counted; a fit in flight
    /// completes): shutdown past the drain timeout.
    pub fn abort(&self) {
        self.abort.store(true, Ordering::Relaxed);
    }

    /// Lets the workers finish what is queued, then stop.
    pub fn close(&self) {
        lock(&self.ready.queue).closed = true;
        self.ready.wake.notify_all();
    }
}

impl Drop for FitPool {
    fn drop(&mut self) {
        self.close();
    }
}

/// A worker's loop: run the stream at the head, put it back at the tail if it has more work.
fn work(ready: &RunQueue, sink: &dyn Sink, abort: &AtomicBool) {
    while let Some(stream) = ready.pop() {
        if catch_unwind(AssertUnwindSafe(|| stream.run_batch(sink, abort))).is_err() {
            error!(stream = %stream.name, "fit worker panicked; the stream carries on");
        }
        let more = {
            let mut w = lock(&stream.work);
            if w.jobs.is_empty() {
                w.busy = false;
            }
            w.busy
        };
        if more {
            ready.push(stream);
        } else {
            ready.busy.fetch_sub(1, Ordering::AcqRel);
        }
    }
}
