//! Keep-warm spinners: idle-priority threads that keep the CPUs busy between a robot's ticks.
//!
//! A policy server for one robot works in bursts (an encoder pass every 33-67 ms) and idles in
//! between. On the virtual machines this project is developed on, a core that idles for a few tens
//! of milliseconds runs the next burst about twice as slowly (the vision encoder: 12.7 ms back to
//! back, 24.9 ms after a 50 ms sleep; `python -m ht_service.bench serve` measures it). Holding the
//! guest's idle loop in its polling state (`/dev/cpu_dma_latency` = 0) does not help; a thread
//! that keeps computing does. These threads run under Linux's `SCHED_IDLE` policy, so any other
//! runnable thread (the model's, the event loop's, another program's) preempts them: they use
//! only CPU time that would otherwise be idle, at the cost of power.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::Arc;

use crate::error::{DspError, Result};

/// Running spinner threads; [`KeepWarm::stop`] (or drop) tells them to end.
///
/// `stop` does not join: an idle-priority thread gets CPU only when nothing else wants it, so on
/// a busy machine it can take a second to notice the flag (measured: 0.5-0.9 s with both cores
/// busy), and the caller (the server's event loop, when the last session closes) must not wait
/// for that. [`KeepWarm::threads`] counts the threads that have not ended yet.
#[derive(Debug)]
pub struct KeepWarm {
    stop: Arc<AtomicBool>,
    rounds: Arc<AtomicU64>,
    live: Arc<AtomicUsize>,
}

/// Decrements the live count when a spinner thread ends, however it ends.
struct Live(Arc<AtomicUsize>);

impl Drop for Live {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// Lower the calling thread to `SCHED_IDLE` (Linux); an error names why it could not be done.
fn idle_priority() -> std::result::Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: pid 0 is the calling thread; `param` is a valid sched_param for SCHED_IDLE.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) };
        if rc != 0 {
            return Err(format!(
                "sched_setscheduler(SCHED_IDLE) failed: {}",
                std::io::Error::last_os_error()
            ));
        }
        // SAFETY: querying the calling thread's policy has no preconditions.
        let policy = unsafe { libc::sched_getscheduler(0) };
        if policy != libc::SCHED_IDLE {
            return Err(format!(
                "the thread's policy is {policy} after setting SCHED_IDLE"
            ));
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err("keep-warm threads need Linux's SCHED_IDLE scheduling policy".to_string())
    }
}

impl KeepWarm {
    /// Start `threads` spinners (1..=1024). Fails, with every thread told to end, when one
    /// cannot be given idle priority: a spinner at normal priority would take CPU from the work.
    pub fn start(threads: usize) -> Result<KeepWarm> {
        if threads == 0 || threads > 1024 {
            return Err(DspError::value(format!(
                "keep-warm threads must be in 1..=1024, got {threads}"
            )));
        }
        let warm = KeepWarm {
            stop: Arc::new(AtomicBool::new(false)),
            rounds: Arc::new(AtomicU64::new(0)),
            live: Arc::new(AtomicUsize::new(0)),
        };
        let (tx, rx) = mpsc::channel();
        for i in 0..threads {
            let (stop, rounds, tx) = (warm.stop.clone(), warm.rounds.clone(), tx.clone());
            warm.live.fetch_add(1, Ordering::Relaxed);
            let live = Live(warm.live.clone());
            let spawned = std::thread::Builder::new()
                .name(format!("ht-keep-warm-{i}"))
                .spawn(move || {
                    let _live = live;
                    let ok = idle_priority();
                    let started = ok.is_ok();
                    let _ = tx.send(ok);
                    if !started {
                        return;
                    }
                    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
                    while !stop.load(Ordering::Relaxed) {
                        // real work, not a PAUSE loop: the guest's own polling idle loop (PAUSE)
                        // does not keep the core fast
                        for _ in 0..4096 {
                            x = std::hint::black_box(x.rotate_left(7) ^ x.wrapping_mul(31));
                        }
                        rounds.fetch_add(1, Ordering::Relaxed);
                    }
                });
            // a thread that was not spawned dropped its `Live` with the closure
            if let Err(e) = spawned {
                warm.stop();
                return Err(DspError::value(format!(
                    "could not start a keep-warm thread: {e}"
                )));
            }
        }
        drop(tx);
        for _ in 0..threads {
            let why = match rx.recv() {
                Ok(Ok(())) => continue,
                Ok(Err(why)) => why,
                Err(_) => "a keep-warm thread ended before it started".to_string(),
            };
            warm.stop();
            return Err(DspError::value(why));
        }
        Ok(warm)
    }

    /// Spinner threads that have not ended yet.
    pub fn threads(&self) -> usize {
        self.live.load(Ordering::Relaxed)
    }

    /// Rounds of work done so far, over all threads (it grows only while CPU time is idle).
    pub fn rounds(&self) -> u64 {
        self.rounds.load(Ordering::Relaxed)
    }

    /// Tell every thread to end, without waiting for them; idempotent.
    pub fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

impl Drop for KeepWarm {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    #[test]
    fn rejects_bad_thread_counts() {
        let err = KeepWarm::start(0).expect_err("0 threads must be refused");
        assert!(err.message.contains("1..=1024"), "{}", err.message);
        assert!(KeepWarm::start(5000).is_err());
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn spins_at_idle_priority_and_stops() {
        let warm = KeepWarm::start(2).expect("SCHED_IDLE is always allowed for own threads");
        assert_eq!(warm.threads(), 2);
        let before = warm.rounds();
        std::thread::sleep(Duration::from_millis(100));
        let during = warm.rounds();
        assert!(during > before, "the spinners did no work in 100 ms");
        warm.stop();
        let deadline = Instant::now() + Duration::from_secs(10);
        while warm.threads() > 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(warm.threads(), 0, "the spinners did not end after stop");
        let after = warm.rounds();
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(warm.rounds(), after, "a spinner kept running after stop");
        warm.stop(); // idempotent
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn the_calling_thread_keeps_its_own_policy() {
        let _warm = KeepWarm::start(1).expect("one spinner");
        // SAFETY: querying the calling thread's policy has no preconditions.
        assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_OTHER);
    }
}
