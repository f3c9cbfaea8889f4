//! Running under systemd (`config/systemd/endo-edge.service`, `Type=notify`): READY once the
//! pipeline runs, a status line for `systemctl status`, and watchdog pings only while the
//! pipeline makes progress, so that a stalled pipeline is restarted by systemd
//! (`WatchdogSec`, `Restart=on-failure`). Outside systemd (no `NOTIFY_SOCKET`) every call is a
//! no-op.

use endo_core::stats::PipelineReport;
use sd_notify::NotifyState;
use std::time::{Duration, Instant};

/// What tells progress: the source loop's counters and the frames completed.
pub fn progress(r: &PipelineReport) -> (u64, u64) {
    (r.source.captured + r.source.errors + r.source.late + r.source.pool_exhausted, r.completed)
}

/// The service manager's side of a run.
pub struct Service {
    /// Ping period (half of `WatchdogSec`), when the watchdog is on.
    period: Option<Duration>,
    /// How long without progress counts as a stall: `WatchdogSec`.
    stall_after: Duration,
    last_ping: Instant,
    last: (u64, u64),
    last_change: Instant,
    stalled: bool,
}

impl Service {
    /// Reads the watchdog settings systemd gave this process.
    pub fn from_env() -> Self {
        let mut usec = 0;
        let on = sd_notify::watchdog_enabled(false, &mut usec) && usec > 0;
        Self::with_watchdog(on.then(|| Duration::from_micros(usec)))
    }

    /// A service with the watchdog at `watchdog` (none: no pings).
    pub fn with_watchdog(watchdog: Option<Duration>) -> Self {
        let now = Instant::now();
        Self {
            period: watchdog.map(|w| w / 2),
            stall_after: watchdog.unwrap_or(Duration::MAX),
            last_ping: now,
            last: (0, 0),
            last_change: now,
            stalled: false,
        }
    }

    /// The pipeline runs: READY.
    pub fn ready(&self, what: &str) {
        notify(&[NotifyState::Ready, NotifyState::Status(what)]);
    }

    /// Called from the status loop: pings the watchdog when due and the pipeline moved within
    /// the last `WatchdogSec`; says so once when it stops moving. Returns true when a ping is
    /// due and was sent.
    pub fn tick(&mut self, p: (u64, u64), status: &str) -> bool {
        let now = Instant::now();
        if p != self.last {
            self.last = p;
            self.last_change = now;
            if self.stalled {
                tracing::info!("the pipeline moves again; watchdog pings resume");
                self.stalled = false;
            }
        }
        let Some(period) = self.period else { return false };
        if now.duration_since(self.last_ping) < period {
            return false;
        }
        if now.duration_since(self.last_change) >= self.stall_after {
            if !self.stalled {
                tracing::error!(
                    "no progress for {:?}: the watchdog is no longer pinged, so the service manager restarts the appliance",
                    self.stall_after
                );
                self.stalled = true;
            }
            return false;
        }
        self.last_ping = now;
        notify(&[NotifyState::Watchdog, NotifyState::Status(status)]);
        true
    }

    /// The run is ending.
    pub fn stopping(&self) {
        notify(&[NotifyState::Stopping]);
    }
}

fn notify(state: &[NotifyState]) {
    if let Err(e) = sd_notify::notify(false, state) {
        tracing::warn!("cannot notify the service manager: {e}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(captured: u64, completed: u64) -> (u64, u64) {
        (captured, completed)
    }

    #[test]
    fn pings_while_frames_move_and_stops_when_they_do_not() {
        let mut s = Service::with_watchdog(Some(Duration::from_millis(200)));
        // Half the watchdog period between pings.
        assert!(!s.tick(report(1, 1), "x"), "not due yet");
        std::thread::sleep(Duration::from_millis(120));
        assert!(s.tick(report(5, 4), "x"), "due, and frames moved");
        // No progress for longer than the watchdog: no more pings.
        std::thread::sleep(Duration::from_millis(250));
        assert!(!s.tick(report(5, 4), "x"));
        assert!(s.stalled);
        // Progress again: pings resume when due.
        std::thread::sleep(Duration::from_millis(120));
        assert!(s.tick(report(6, 5), "x"));
        assert!(!s.stalled);
    }

    #[test]
    fn without_a_watchdog_nothing_is_sent() {
        let mut s = Service::with_watchdog(None);
        std::thread::sleep(Duration::from_millis(10));
        assert!(!s.tick(report(1, 1), "x"));
    }
}
