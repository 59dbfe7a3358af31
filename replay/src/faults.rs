//! Fault injection for the segment log, driven from tests: make the n-th create, write,
//! fsync, truncate, remove or rename of the log fail with `ENOSPC` or `EIO`, or write only
//! a prefix of a buffer before failing (a short write on a full disk). A shard is given an
//! injector through [`crate::config::ShardConfig::faults`]; without one the log does real
//! I/O only. Real full-disk behaviour is tested on a small tmpfs as well.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// A log operation that can be made to fail.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FaultOp {
    /// Creating a segment file.
    Create,
    /// Writing to a segment.
    Write,
    /// fsync of a segment or the directory.
    Sync,
    /// Truncating a segment.
    Truncate,
    /// Deleting a segment.
    Remove,
    /// Renaming (quarantine copies).
    Rename,
}

/// How an operation fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// `ENOSPC`: no space left on the device.
    NoSpace,
    /// `EIO`: an I/O error.
    Io,
    /// Writes the first `n` bytes of the buffer, then fails with `ENOSPC`.
    ShortWrite(usize),
}

impl Fault {
    /// The error this fault raises.
    pub fn error(self) -> std::io::Error {
        match self {
            Fault::NoSpace | Fault::ShortWrite(_) => std::io::Error::from_raw_os_error(28),
            Fault::Io => std::io::Error::from_raw_os_error(5),
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Rule {
    op: FaultOp,
    /// First occurrence (1-based, counted from when the rule was added) that fails.
    from: u64,
    /// Occurrences that fail from then on (`u64::MAX`: all).
    times: u64,
    fault: Fault,
}

#[derive(Debug, Default)]
struct State {
    rules: Vec<(Rule, u64)>,
    counts: HashMap<FaultOp, u64>,
    injected: u64,
}

/// A shared, clonable fault plan.
#[derive(Debug, Clone, Default)]
pub struct FaultInjector(Arc<Mutex<State>>);

impl FaultInjector {
    /// A plan with no faults yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Fails the `nth` next `op` (1 = the very next) with `fault`, once.
    pub fn fail_nth(&self, op: FaultOp, nth: u64, fault: Fault) {
        self.add(Rule { op, from: nth.max(1), times: 1, fault });
    }

    /// Fails every `op` from the next one on with `fault`, until [`FaultInjector::clear`].
    pub fn fail_always(&self, op: FaultOp, fault: Fault) {
        self.add(Rule { op, from: 1, times: u64::MAX, fault });
    }

    fn add(&self, rule: Rule) {
        if let Ok(mut s) = self.0.lock() {
            let seen = s.counts.get(&rule.op).copied().unwrap_or(0);
            s.rules.push((rule, seen));
        }
    }

    /// Removes every rule (space came back).
    pub fn clear(&self) {
        if let Ok(mut s) = self.0.lock() {
            s.rules.clear();
        }
    }

    /// Faults raised so far.
    pub fn injected(&self) -> u64 {
        self.0.lock().map(|s| s.injected).unwrap_or(0)
    }

    /// Counts one `op` and returns the fault it must raise, if any.
    pub fn check(&self, op: FaultOp) -> Option<Fault> {
        let mut s = self.0.lock().ok()?;
        let n = {
            let c = s.counts.entry(op).or_insert(0);
            *c += 1;
            *c
        };
        let hit = s.rules.iter().filter(|(r, _)| r.op == op).find_map(|(r, base)| {
            let k = n - base;
            (k >= r.from && k - r.from < r.times).then_some(r.fault)
        });
        if hit.is_some() {
            s.injected += 1;
        }
        hit
    }
}

/// Raises the injected fault of `op`, if any (`Ok` without an injector).
pub fn check(faults: Option<&FaultInjector>, op: FaultOp) -> std::io::Result<()> {
    match faults.and_then(|f| f.check(op)) {
        Some(fault) => Err(fault.error()),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nth_and_always_rules_count_from_when_they_were_added() {
        let f = FaultInjector::new();
        assert!(f.check(FaultOp::Write).is_none());
        f.fail_nth(FaultOp::Write, 2, Fault::NoSpace);
        assert!(f.check(FaultOp::Write).is_none());
        assert_eq!(f.check(FaultOp::Write), Some(Fault::NoSpace));
        assert!(f.check(FaultOp::Write).is_none(), "once only");
        assert!(f.check(FaultOp::Sync).is_none(), "other operations are unaffected");
        f.fail_always(FaultOp::Sync, Fault::Io);
        assert_eq!(f.check(FaultOp::Sync), Some(Fault::Io));
        assert_eq!(f.check(FaultOp::Sync), Some(Fault::Io));
        f.clear();
        assert!(f.check(FaultOp::Sync).is_none());
        assert_eq!(f.injected(), 3);
        assert_eq!(Fault::NoSpace.error().raw_os_error(), Some(28));
    }
}
