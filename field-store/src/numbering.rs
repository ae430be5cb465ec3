//! Which version numbers a store may give out, so that stores mirroring each other never
//! give the same number to two different versions.
//!
//! Each of `of` mirrored stores holds one `slot` (1..=of) and numbers new versions only
//! with `version % of == slot % of` (slot 1 of 2: 1, 3, 5, ...; slot 2 of 2: 2, 4, 6,
//! ...), the scheme of MySQL's `auto_increment_increment` / `auto_increment_offset` for
//! multi-primary replication. The classes are disjoint, so two stores publishing at the
//! same moment, even while the link between them is down, cannot collide; a mirrored
//! version keeps its number and never replaces one already stored. No coordination is
//! needed, at the price of gaps in each field's numbering. A store that never mirrors
//! is slot 1 of 1 and numbers 1, 2, 3, ...

use serde::{Deserialize, Serialize};

/// A store's share of the version numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Numbering {
    /// This store's slot, 1..=of.
    pub slot: u64,
    /// How many stores mirror each other.
    pub of: u64,
}

impl Default for Numbering {
    /// A store on its own: every number is its to give.
    fn default() -> Self {
        Self { slot: 1, of: 1 }
    }
}

impl Numbering {
    pub fn new(slot: u64, of: u64) -> Result<Self, String> {
        if of == 0 || slot == 0 || slot > of {
            return Err(format!("slot {slot} of {of}: the slot must be 1..={of} and at least one store"));
        }
        Ok(Self { slot, of })
    }

    /// Whether this store may give `version` to a new version.
    pub fn owns(&self, version: u64) -> bool {
        version > 0 && version % self.of == self.slot % self.of
    }

    /// The smallest number this store owns above `latest` (the newest number the store
    /// knows for the field, its own or mirrored).
    pub fn next_after(&self, latest: u64) -> u64 {
        let rest = self.slot % self.of;
        let candidate = latest + 1;
        candidate + (rest + self.of - candidate % self.of) % self.of
    }

    /// The first numbers this store gives out, for messages.
    pub fn describe(&self) -> String {
        let first: Vec<String> = (0..3).map(|i| (self.slot + i * self.of).to_string()).collect();
        format!("slot {} of {} numbers {}, ...", self.slot, self.of, first.join(", "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_lone_store_numbers_every_version_and_two_slots_alternate() {
        let lone = Numbering::default();
        assert_eq!((lone.next_after(0), lone.next_after(7)), (1, 8));
        let (a, b) = (Numbering::new(1, 2).unwrap(), Numbering::new(2, 2).unwrap());
        assert_eq!([a.next_after(0), a.next_after(1), a.next_after(2)], [1, 3, 3]);
        assert_eq!([b.next_after(0), b.next_after(1), b.next_after(2)], [2, 2, 4]);
        assert!(!a.owns(0) && a.owns(1) && !a.owns(2) && b.owns(2));
        assert_eq!(a.describe(), "slot 1 of 2 numbers 1, 3, 5, ...");
        for (slot, of) in [(0, 2), (3, 2), (1, 0)] {
            assert!(Numbering::new(slot, of).is_err(), "{slot} of {of}");
        }
    }

    proptest! {
        #[test]
        fn distinct_slots_never_give_the_same_number(of in 1u64..8, s1 in 1u64..8, s2 in 1u64..8, latest in 0u64..10_000) {
            prop_assume!(s1 <= of && s2 <= of);
            let (a, b) = (Numbering::new(s1, of).unwrap(), Numbering::new(s2, of).unwrap());
            let next = a.next_after(latest);
            prop_assert!(next > latest && a.owns(next) && next - latest <= of);
            prop_assert_eq!(b.owns(next), s1 == s2);
        }
    }
}
