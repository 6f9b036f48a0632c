//! A fixed pool of fit workers: plain OS threads, so a CG fit (seconds of CPU) never runs on the
//! async runtime's threads. Jobs are taken earliest deadline first (EDF; jobs without one last,
//! ties in arrival order): the fit whose line is due soonest runs first. Since a session has at
//! most one fit queued or running (see `Service::schedule_fit`), a busy session cannot queue a
//! second job ahead of another session's first.
//!
//! The workers run at a lower CPU priority (nice +10 on Linux) than the provisional path (the
//! async runtime and its blocking threads), so a line's conditioning preempts a running fit.
//!
//! A fit taken while fewer fits than cores are running gets the idle cores too: its job is
//! handed faer's `Par::rayon(1 + idle)` for the large products and factorisations, run on the
//! pool's own rayon threads, which are as nice as the workers (so the provisional path keeps
//! its priority over every thread of a fit). A fit taken while the cores are busy gets
//! `Par::Seq`; a fit already running keeps what it was handed.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use faer::Par;

use super::deadline::Clock;

/// What a worker tells a job it takes from the queue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Taken {
    /// Time in the queue.
    pub waited: Duration,
    /// Jobs still queued behind it.
    pub behind: usize,
    /// Workers of the pool.
    pub threads: usize,
    /// The parallelism the job may use: `Par::rayon(1 + idle cores)` while fewer fits than
    /// cores run (this one counted), else `Par::Seq`.
    pub par: Par,
}

type Job = Box<dyn FnOnce(Taken) + Send + 'static>;

struct Entry {
    /// (deadline, or none = last), arrival order.
    key: (Option<Instant>, u64),
    queued_at: Instant,
    job: Job,
}

impl Entry {
    fn order(&self) -> (bool, Option<Instant>, u64) {
        (self.key.0.is_none(), self.key.0, self.key.1)
    }
}

impl PartialEq for Entry {
    fn eq(&self, other: &Self) -> bool {
        self.order() == other.order()
    }
}
impl Eq for Entry {}
impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Entry {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.order().cmp(&other.order())
    }
}

#[derive(Default)]
struct Queue {
    jobs: BinaryHeap<Reverse<Entry>>,
    seq: u64,
    stopped: bool,
}

struct Shared {
    queue: Mutex<Queue>,
    ready: Condvar,
    clock: Arc<dyn Clock>,
    threads: usize,
    /// Cores of the machine.
    cores: usize,
    /// Jobs running now.
    running: AtomicUsize,
    /// The threads a parallel fit's faer calls run on (nice like the workers); none on a
    /// single core.
    helpers: Option<rayon::ThreadPool>,
}

/// The fit workers.
pub struct FitPool {
    shared: Arc<Shared>,
    workers: Mutex<Vec<JoinHandle<()>>>,
}

impl std::fmt::Debug for FitPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FitPool")
            .field("threads", &self.shared.threads)
            .finish_non_exhaustive()
    }
}

/// How much nicer than the server a fit worker runs.
const FIT_NICENESS: i32 = 10;

/// Lowers the calling thread's CPU priority to the server's nice value + 10 (at most 19), so an
/// operator who runs the server at, say, nice -5 (systemd `Nice=`) raises both paths together and
/// the fits stay 10 below the provisional path (Linux: a thread is a task `setpriority` takes by
/// its id; it starts at the nice value of the thread that made the pool). Best effort: a failure
/// leaves it as it was.
fn lower_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: gettid, getpriority and setpriority take and return plain integers, and errno is
    // this thread's; no memory is shared.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        // -1 is a valid nice value: only errno tells a failure.
        *libc::__errno_location() = 0;
        let now = libc::getpriority(libc::PRIO_PROCESS, tid);
        if now == -1 && *libc::__errno_location() != 0 {
            return;
        }
        let _ = libc::setpriority(libc::PRIO_PROCESS, tid, (now + FIT_NICENESS).min(19));
    }
}

impl FitPool {
    /// Starts `threads` workers (at least one), reading the time from `clock`; a lone fit may
    /// use every core of the machine.
    pub fn new(threads: usize, clock: Arc<dyn Clock>) -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self::with_cores(threads, cores, clock)
    }

    /// [`Self::new`] on a machine of `cores` cores (1: every fit runs sequentially).
    pub fn with_cores(threads: usize, cores: usize, clock: Arc<dyn Clock>) -> Self {
        let threads = threads.max(1);
        let cores = cores.max(1);
        let helpers = (cores > 1)
            .then(|| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(cores)
                    .thread_name(|k| format!("sqdm-fit-par-{k}"))
                    .start_handler(|_| lower_priority())
                    .build()
                    .ok()
            })
            .flatten();
        let shared = Arc::new(Shared {
            queue: Mutex::new(Queue::default()),
            ready: Condvar::new(),
            clock,
            threads,
            cores,
            running: AtomicUsize::new(0),
            helpers,
        });
        let workers = (0..threads)
            .map(|k| {
                let shared = shared.clone();
                std::thread::Builder::new()
                    .name(format!("sqdm-fit-{k}"))
                    .spawn(move || {
                        lower_priority();
                        worker(&shared)
                    })
                    .expect("spawning a fit worker thread")
            })
            .collect();
        Self {
            shared,
            workers: Mutex::new(workers),
        }
    }

    /// Workers.
    pub fn threads(&self) -> usize {
        self.shared.threads
    }

    /// Queues a job due at `deadline` (`None`: after every job with one). Returns `false` (and
    /// drops the job) once the pool is stopped.
    pub fn submit(
        &self,
        deadline: Option<Instant>,
        job: impl FnOnce(Taken) + Send + 'static,
    ) -> bool {
        let queued_at = self.shared.clock.now();
        let Ok(mut q) = self.shared.queue.lock() else {
            return false;
        };
        if q.stopped {
            return false;
        }
        q.seq += 1;
        let key = (deadline, q.seq);
        q.jobs.push(Reverse(Entry {
            key,
            queued_at,
            job: Box::new(job),
        }));
        drop(q);
        self.shared.ready.notify_one();
        true
    }

    /// Jobs waiting for a worker.
    pub fn queued(&self) -> usize {
        self.shared.queue.lock().map_or(0, |q| q.jobs.len())
    }

    /// Drops the queued jobs and lets the workers exit after their current job. Does not wait:
    /// a fit stops at its own deadline, and the process may exit before that.
    pub fn stop(&self) {
        if let Ok(mut q) = self.shared.queue.lock() {
            q.stopped = true;
            q.jobs.clear();
        }
        self.shared.ready.notify_all();
    }

    /// Waits for the workers to exit (after [`Self::stop`]).
    pub fn join(&self) {
        let workers = self
            .workers
            .lock()
            .map(|mut w| std::mem::take(&mut *w))
            .unwrap_or_default();
        for w in workers {
            let _ = w.join();
        }
    }
}

impl Drop for FitPool {
    fn drop(&mut self) {
        self.stop();
    }
}

fn worker(shared: &Shared) {
    loop {
        let (entry, behind) = {
            let Ok(mut q) = shared.queue.lock() else {
                return;
            };
            loop {
                if q.stopped {
                    return;
                }
                if let Some(Reverse(e)) = q.jobs.pop() {
                    break (e, q.jobs.len());
                }
                q = match shared.ready.wait(q) {
                    Ok(q) => q,
                    Err(_) => return,
                };
            }
        };
        let running = shared.running.fetch_add(1, Ordering::SeqCst) + 1;
        let idle = shared.cores.saturating_sub(running);
        let helpers = shared.helpers.as_ref().filter(|_| idle > 0);
        let taken = Taken {
            waited: shared
                .clock
                .now()
                .saturating_duration_since(entry.queued_at),
            behind,
            threads: shared.threads,
            par: match helpers {
                Some(_) => Par::rayon(1 + idle),
                None => Par::Seq,
            },
        };
        let job = entry.job;
        // A panicking fit must not take the worker down with it.
        let run = std::panic::AssertUnwindSafe(move || job(taken));
        let _ = match helpers {
            // On a helper thread, so that faer's rayon calls stay on the pool's nice threads.
            Some(h) => h.install(|| std::panic::catch_unwind(run)),
            None => std::panic::catch_unwind(run),
        };
        shared.running.fetch_sub(1, Ordering::SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::deadline::SystemClock;
    use std::sync::mpsc;

    fn pool(threads: usize) -> FitPool {
        FitPool::new(threads, Arc::new(SystemClock))
    }

    /// Blocks the pool's only worker until the returned sender sends (or drops).
    fn occupy(pool: &FitPool) -> mpsc::Sender<()> {
        let (release, blocked) = mpsc::channel::<()>();
        pool.submit(None, move |_| {
            let _ = blocked.recv();
        });
        while pool.queued() > 0 {
            std::thread::yield_now();
        }
        release
    }

    #[cfg(target_os = "linux")]
    fn this_threads_nice() -> i32 {
        // SAFETY: plain integers in and out.
        unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::getpriority(libc::PRIO_PROCESS, tid)
        }
    }

    /// Relative to the server's own priority, so an operator's `Nice=` moves both paths.
    #[cfg(target_os = "linux")]
    #[test]
    fn workers_run_ten_nicer_than_the_thread_that_made_the_pool() {
        let (tx, rx) = mpsc::channel();
        let made = std::thread::spawn(move || {
            // SAFETY: plain integers in and out; this thread only.
            unsafe {
                let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
                libc::setpriority(libc::PRIO_PROCESS, tid, 3);
            }
            let base = this_threads_nice();
            let pool = pool(1);
            pool.submit(None, move |_| tx.send(this_threads_nice()).unwrap());
            (base, rx.recv_timeout(Duration::from_secs(10)).unwrap())
        });
        let (base, worker) = made.join().unwrap();
        assert_eq!(base, 3);
        assert_eq!(worker, 13);
    }

    #[test]
    fn runs_jobs_off_the_caller_thread_earliest_deadline_first() {
        let pool = pool(1);
        let release = occupy(&pool);
        let (tx, rx) = mpsc::channel();
        let caller = std::thread::current().id();
        let t0 = Instant::now();
        // Queued in this order; due in another, two without a deadline, two due together.
        let due = [Some(5), None, Some(1), Some(3), None, Some(3), Some(2)];
        for (k, d) in due.into_iter().enumerate() {
            let tx = tx.clone();
            let deadline = d.map(|s| t0 + Duration::from_secs(s));
            assert!(pool.submit(deadline, move |taken| {
                tx.send((k, taken.behind, std::thread::current().id()))
                    .unwrap();
            }));
        }
        assert_eq!(pool.queued(), 7);
        drop(release);
        let got: Vec<_> = (0..7).map(|_| rx.recv().unwrap()).collect();
        // Earliest first; ties and the undated in arrival order, the undated last.
        assert_eq!(
            got.iter().map(|g| g.0).collect::<Vec<_>>(),
            vec![2, 6, 3, 5, 0, 1, 4]
        );
        assert_eq!(
            got.iter().map(|g| g.1).collect::<Vec<_>>(),
            vec![6, 5, 4, 3, 2, 1, 0]
        );
        assert!(got.iter().all(|g| g.2 != caller));
        pool.stop();
        assert!(!pool.submit(None, |_| {}));
        pool.join();
    }

    /// A lone fit is handed every core, and runs on a thread as nice as the workers; one taken
    /// while another runs on a 2-core machine is sequential.
    #[test]
    fn a_lone_fit_gets_the_idle_cores_at_the_workers_priority() {
        let pool = FitPool::with_cores(2, 2, Arc::new(SystemClock));
        let (tx, rx) = mpsc::channel();
        let (release, blocked) = mpsc::channel::<()>();
        let t = tx.clone();
        pool.submit(None, move |taken| {
            #[cfg(target_os = "linux")]
            let nice = this_threads_nice();
            #[cfg(not(target_os = "linux"))]
            let nice = 0;
            t.send((taken.par, nice)).unwrap();
            let _ = blocked.recv();
        });
        let (first, nice) = rx.recv_timeout(Duration::from_secs(10)).unwrap();
        assert_eq!(first, Par::rayon(2));
        #[cfg(target_os = "linux")]
        {
            let here = this_threads_nice();
            assert_eq!(nice, (here + FIT_NICENESS).min(19));
        }
        let _ = nice;
        pool.submit(None, move |taken| tx.send((taken.par, 0)).unwrap());
        let (second, _) = rx.recv_timeout(Duration::from_secs(10)).unwrap();
        assert_eq!(second, Par::Seq);
        drop(release);
        let single = FitPool::with_cores(2, 1, Arc::new(SystemClock));
        let (tx, rx) = mpsc::channel();
        single.submit(None, move |taken| tx.send(taken.par).unwrap());
        assert_eq!(rx.recv_timeout(Duration::from_secs(10)).unwrap(), Par::Seq);
    }

    #[test]
    fn a_panicking_job_does_not_kill_the_worker() {
        let pool = pool(1);
        pool.submit(None, |_| panic!("boom"));
        let (tx, rx) = mpsc::channel();
        pool.submit(None, move |_| tx.send(1).unwrap());
        assert_eq!(
            rx.recv_timeout(std::time::Duration::from_secs(5)).unwrap(),
            1
        );
    }
}
