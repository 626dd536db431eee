//! Pairing two message streams by control step (state with reference, state with command):
//! each arrives on its own topic, in any order, possibly repeated.

use std::collections::BTreeMap;

/// Messages of two kinds kept by step until both of a step are there. At most `capacity`
/// steps of each kind are kept; older ones are dropped (their partner never came).
#[derive(Debug)]
pub struct StepPairs<A, B> {
    a: BTreeMap<u64, A>,
    b: BTreeMap<u64, B>,
    capacity: usize,
}

impl<A, B> StepPairs<A, B> {
    pub fn new(capacity: usize) -> Self {
        Self { a: BTreeMap::new(), b: BTreeMap::new(), capacity: capacity.max(1) }
    }

    pub fn insert_a(&mut self, step: u64, a: A) {
        self.a.insert(step, a);
        while self.a.len() > self.capacity {
            self.a.pop_first();
        }
    }

    pub fn insert_b(&mut self, step: u64, b: B) {
        self.b.insert(step, b);
        while self.b.len() > self.capacity {
            self.b.pop_first();
        }
    }

    /// Every complete pair, oldest step first, removed from the store.
    pub fn take_ready(&mut self) -> Vec<(u64, A, B)> {
        let ready: Vec<u64> = self.a.keys().copied().filter(|k| self.b.contains_key(k)).collect();
        ready.into_iter().map(|k| (k, self.a.remove(&k).expect("listed"), self.b.remove(&k).expect("listed"))).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_by_step_in_any_order_and_forgets_the_oldest() {
        let mut p: StepPairs<&str, i32> = StepPairs::new(2);
        p.insert_b(1, 10);
        assert!(p.take_ready().is_empty());
        p.insert_a(1, "one");
        assert_eq!(p.take_ready(), vec![(1, "one", 10)]);
        assert!(p.take_ready().is_empty());
        for k in 2..5 {
            p.insert_a(k, "x");
        }
        p.insert_b(2, 20);
        assert!(p.take_ready().is_empty(), "step 2 was dropped beyond the capacity");
        p.insert_b(4, 40);
        assert_eq!(p.take_ready(), vec![(4, "x", 40)]);
    }
}
