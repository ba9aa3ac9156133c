//! The learner's libtorch thread: one OS thread owns the agent and runs every update, weights
//! export and checkpoint of a learner, so that libtorch's OpenMP team is made once and kept.
//!
//! Why a thread of its own: GNU OpenMP gives each OS thread that opens a parallel region a team
//! of its own. The learner's async loop runs on tokio's workers, and an update run there with
//! `block_in_place` lands on whichever worker polls the loop, so a run collects one team per
//! worker. Once libgomp manages more threads than the machine has cores, it stops spinning
//! between parallel regions and puts its threads to sleep at each one (GOMP_SPINCOUNT's
//! throttled count), and an update with two threads is no faster than one. Measured on
//! EPYC-Z5, PPO-TAP's CircleSquare iteration with two libtorch threads (`docs/results.md`,
//! "Two libtorch threads for the learner"): 15.1-15.7 s inside `tap train` with the update on a
//! tokio worker (1.1 cores busy, 0.2 of them in the kernel), 11.1 s in `tap bench learner`.

use crate::agent::Agent;
use std::panic::AssertUnwindSafe;
use std::sync::mpsc;
use std::thread::JoinHandle;

/// A job for the thread: runs on the agent, sends its own result back.
type Job = Box<dyn FnOnce(&mut Agent) + Send>;

/// The thread that owns the agent. Dropping it lets the thread finish its queued jobs and end.
pub struct UpdateThread {
    jobs: Option<mpsc::Sender<Job>>,
    handle: Option<JoinHandle<()>>,
}

impl UpdateThread {
    /// Starts the thread, sets its libtorch intra-op threads (`threads`, zero: the process's
    /// count) and makes the agent there with `make`.
    ///
    /// libtorch keeps one intra-op count for the process and applies it to each thread at the
    /// thread's first operator; a count set on this thread is set for the process too. So the
    /// process's count is put back at once, and only this thread keeps `threads`: the actors
    /// and evaluators beside it in `tap train` keep theirs.
    pub fn spawn(
        threads: usize,
        make: impl FnOnce() -> Agent + Send + 'static,
    ) -> std::io::Result<Self> {
        let (jobs, queue) = mpsc::channel::<Job>();
        let (ready, started) = mpsc::channel::<i32>();
        let handle = std::thread::Builder::new()
            .name("tap-learner-updates".into())
            .spawn(move || {
                // The process's count, which this thread takes at its first call.
                let process = tch::get_num_threads();
                if threads > 0 {
                    tch::set_num_threads(i32::try_from(threads).unwrap_or(i32::MAX));
                }
                let _ = ready.send(process);
                let mut agent = make();
                while let Ok(job) = queue.recv() {
                    job(&mut agent);
                }
            })?;
        if let Ok(process) = started.recv() {
            if threads > 0 {
                tch::set_num_threads(process);
            }
        }
        Ok(Self {
            jobs: Some(jobs),
            handle: Some(handle),
        })
    }

    /// Runs `f` on the agent on the thread and waits for its result without blocking the
    /// async runtime. A panic in `f` is raised again here, in the caller.
    pub async fn run<R: Send + 'static>(
        &self,
        f: impl FnOnce(&mut Agent) -> R + Send + 'static,
    ) -> R {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let job: Job = Box::new(move |agent| {
            let result = std::panic::catch_unwind(AssertUnwindSafe(|| f(agent)));
            let _ = tx.send(result);
        });
        let sent = self.jobs.as_ref().map(|jobs| jobs.send(job));
        match (sent, rx.await) {
            (Some(Ok(())), Ok(Ok(result))) => result,
            (_, Ok(Err(panic))) => std::panic::resume_unwind(panic),
            // The thread is gone: only a panic while making the agent ends it early.
            _ => panic!("the learner's update thread has stopped"),
        }
    }
}

impl Drop for UpdateThread {
    fn drop(&mut self) {
        drop(self.jobs.take());
        if let Some(handle) = self.handle.take() {
            let _ = handle.join();
        }
    }
}
