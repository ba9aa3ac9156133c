//! The learner's second thread: a one-thread pool that runs half of an update's work while the
//! update thread runs the other half (the twin critics in `critic_pair`, the two halves of the
//! batch's episodes in `backbone_halves`).
//!
//! Why a kept thread and not libtorch's own: at the update's shapes an operator is too small to
//! split across an OpenMP team (two libtorch threads do not pay even in `tap bench learner`,
//! `docs/design-decisions.md`), but an update holds independent operator sequences, and two of
//! those on two kept threads run in about the time of one. A thread spawned for each job gave
//! nothing: a fresh thread pays libtorch's and the allocator's per-thread start-up every time.

use std::sync::Arc;

/// A one-thread pool for the second half of a job, or none.
pub struct SecondThread {
    pool: Option<rayon::ThreadPool>,
}

impl SecondThread {
    /// A thread when `on`, else none. A thread the OS refuses leaves every job on the calling
    /// thread, with a warning.
    ///
    /// The thread takes one libtorch thread. libtorch applies its process-wide count to a
    /// thread at the thread's first operator, and setting a thread's count sets the process's
    /// too, so where the process's count is not one (a `tap learner` on its own host) it
    /// becomes one with this thread.
    pub fn new(on: bool) -> Arc<Self> {
        if !on {
            return Arc::new(Self { pool: None });
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(|i| format!("tap-learner-{i}"))
            .start_handler(|_| {
                if tch::get_num_threads() != 1 {
                    tch::set_num_threads(1);
                }
            })
            .build();
        match pool {
            Ok(pool) => Arc::new(Self { pool: Some(pool) }),
            Err(e) => {
                tracing::warn!("the learner updates on one thread: no thread pool ({e})");
                Arc::new(Self { pool: None })
            }
        }
    }

    /// Whether there is a second thread.
    pub fn is_on(&self) -> bool {
        self.pool.is_some()
    }

    /// `(here(), there())`: `here` on the calling thread and `there` at the same time on the
    /// second thread when there is one, else both here, `here` first. The calling thread runs
    /// its half itself rather than waiting on the pool, which saves a wake-up a job.
    pub fn join<A, B: Send>(
        &self,
        here: impl FnOnce() -> A,
        there: impl FnOnce() -> B + Send,
    ) -> (A, B) {
        match &self.pool {
            Some(pool) => {
                let mut b = None;
                let a = pool.in_place_scope(|scope| {
                    scope.spawn(|_| b = Some(there()));
                    here()
                });
                (a, b.expect("the scope returns after its job"))
            }
            None => {
                let a = here();
                (a, there())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_halves_run_and_the_second_runs_elsewhere_when_on() {
        for on in [false, true] {
            let thread = SecondThread::new(on);
            assert_eq!(thread.is_on(), on);
            let here = std::thread::current().id();
            let (a, (b, there)) = thread.join(|| 2, || (3, std::thread::current().id()));
            assert_eq!((a, b), (2, 3));
            assert_eq!(there != here, on, "on {on}");
        }
    }
}
