//! Fault injection: which message of a simulated device's output goes wrong, and how.

use std::collections::BTreeMap;

/// What can go wrong with one message on a link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Fault {
    /// Not sent at all (lost).
    Drop,
    /// Sent twice.
    Duplicate,
    /// A byte flipped after the checksum was computed.
    Corrupt,
    /// Swapped with the next message.
    Reorder,
    /// Preceded by garbage bytes (on byte streams), including a false preamble.
    Garbage,
    /// Cut short (the rest never sent).
    Truncate,
    /// A value out of range or NaN, checksum valid.
    OutOfRange,
    /// A wrong magic / preamble.
    BadMagic,
}

/// Faults by message index, deterministic: a test knows exactly what it injected.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FaultPlan {
    at: BTreeMap<u64, Fault>,
}

impl FaultPlan {
    /// No faults.
    pub fn none() -> Self {
        Self::default()
    }

    /// Adds `fault` at message `index`.
    pub fn at(mut self, index: u64, fault: Fault) -> Self {
        self.at.insert(index, fault);
        self
    }

    /// Adds `fault` at every `period`-th message starting at `offset`, below `until`
    /// (an index already taken keeps its fault).
    pub fn every(mut self, fault: Fault, period: u64, offset: u64, until: u64) -> Self {
        let mut i = offset;
        while i < until && period > 0 {
            self.at.entry(i).or_insert(fault);
            i += period;
        }
        self
    }

    /// The fault of message `index`, if any.
    pub fn fault(&self, index: u64) -> Option<Fault> {
        self.at.get(&index).copied()
    }

    /// How many messages get `fault`.
    pub fn count(&self, fault: Fault) -> u64 {
        self.at.values().filter(|&&f| f == fault).count() as u64
    }

    /// Parses the command-line form: comma-separated `FAULT:PERIOD` (every PERIOD-th message,
    /// e.g. `corrupt:7`) or `FAULT@INDEX` (exactly message INDEX, from 0), applied to the first
    /// `until` messages.
    pub fn parse(s: &str, until: u64) -> Result<Self, String> {
        let mut plan = Self::none();
        for part in s.split(',').filter(|p| !p.is_empty()) {
            let (name, number, exact) = if let Some((n, i)) = part.split_once('@') {
                (n, i, true)
            } else if let Some((n, p)) = part.split_once(':') {
                (n, p, false)
            } else {
                return Err(format!("{part:?}: expected FAULT:PERIOD or FAULT@INDEX"));
            };
            let number: u64 = number
                .parse()
                .map_err(|_| format!("{part:?}: {number:?} is not a whole number"))?;
            let fault = match name {
                "drop" => Fault::Drop,
                "duplicate" => Fault::Duplicate,
                "corrupt" => Fault::Corrupt,
                "reorder" => Fault::Reorder,
                "garbage" => Fault::Garbage,
                "truncate" => Fault::Truncate,
                "range" => Fault::OutOfRange,
                "magic" => Fault::BadMagic,
                _ => return Err(format!(
                    "{name:?}: faults are drop, duplicate, corrupt, reorder, garbage, truncate, range, magic"
                )),
            };
            plan = match (exact, number) {
                (true, i) => plan.at(i, fault),
                (false, 0) => return Err(format!("{part:?}: the period must be at least 1")),
                (false, p) => plan.every(fault, p, p - 1, until),
            };
        }
        Ok(plan)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plans_are_exact_and_parse_from_the_command_line() {
        let p = FaultPlan::parse("corrupt:5,drop:7", 20).unwrap();
        assert_eq!(p.fault(4), Some(Fault::Corrupt));
        assert_eq!(p.fault(6), Some(Fault::Drop));
        assert_eq!(p.count(Fault::Corrupt), 4); // 4, 9, 14, 19
        assert_eq!(p.count(Fault::Drop), 2); // 6, 13
        assert!(FaultPlan::parse("melt:3", 10).is_err());
        assert!(FaultPlan::parse("drop:0", 10).is_err());
        let exact = FaultPlan::parse("drop@3,garbage@5", 10).unwrap();
        assert_eq!(
            (exact.fault(3), exact.fault(5), exact.fault(4)),
            (Some(Fault::Drop), Some(Fault::Garbage), None)
        );
        assert!(FaultPlan::parse("drop", 10).is_err());
    }
}
