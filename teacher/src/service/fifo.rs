//! A bounded map whose oldest entry goes first when it is full: the batcher's answer
//! cache and the adgen backend's frame-feature cache.

use std::collections::{HashMap, VecDeque};
use std::hash::Hash;

pub struct FifoMap<K, V> {
    map: HashMap<K, V>,
    order: VecDeque<K>,
    cap: usize,
}

impl<K: Hash + Eq + Copy, V> FifoMap<K, V> {
    /// At most `cap` entries (0: nothing is kept).
    pub fn new(cap: usize) -> Self {
        FifoMap {
            map: HashMap::new(),
            order: VecDeque::new(),
            cap,
        }
    }

    pub fn get(&self, key: &K) -> Option<&V> {
        self.map.get(key)
    }

    pub fn contains_key(&self, key: &K) -> bool {
        self.map.contains_key(key)
    }

    /// Keeps `v` under `key` unless the key is there already (the first value stays).
    pub fn put(&mut self, key: K, v: V) {
        if self.cap == 0 || self.map.contains_key(&key) {
            return;
        }
        if self.map.len() >= self.cap {
            if let Some(old) = self.order.pop_front() {
                self.map.remove(&old);
            }
        }
        self.order.push_back(key);
        self.map.insert(key, v);
    }

    pub fn clear(&mut self) {
        self.map.clear();
        self.order.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::FifoMap;

    #[test]
    fn the_oldest_entry_goes_first_and_the_first_value_stays() {
        let mut m = FifoMap::new(2);
        m.put(1, "a");
        m.put(1, "b");
        m.put(2, "c");
        m.put(3, "d");
        assert_eq!(m.get(&1), None);
        assert_eq!(m.get(&2), Some(&"c"));
        assert_eq!(m.get(&3), Some(&"d"));
        let mut none = FifoMap::new(0);
        none.put(1, "a");
        assert!(!none.contains_key(&1));
    }
}
