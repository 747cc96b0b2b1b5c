//! A byte-bounded, sharded LRU cache with hit/miss counters.
//!
//! The audio pipeline caches three things whose working sets can outgrow memory:
//! binaural room impulse responses (per listener node, heading and source node), clip
//! segment spectra (per clip second) and finished spectrograms. Each cache holds at
//! most its budget of bytes, evicts the least recently used entry first, and counts
//! hits, misses and evictions so that the hit rate can be reported. Shards (each its
//! own mutex) keep threads that step envs in parallel from queueing on one lock.
//!
//! Evicted values that nobody else holds are kept as spares (a few, per cache) for
//! [`ByteCache::take_spare`], so that a miss refills an old allocation instead of
//! asking the allocator for a fresh one: allocations of the size of a BRIR spectrum
//! (160 KB) come straight from the kernel, and the page faults of zeroing them cost
//! more than the FFTs that fill them.
//!
//! Not a general-purpose cache: values are immutable `Arc`s, and a value larger than a
//! shard's budget is returned but not kept.

use std::collections::{BTreeMap, HashMap};
use std::hash::{BuildHasher, Hash};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use serde::Serialize;

use crate::Result;

/// Shards per cache.
const SHARDS: usize = 8;
/// Evicted values kept for reuse, per cache.
const SPARES: usize = 4;

/// Counters of one cache.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CacheStats {
    pub hits: u64,
    pub misses: u64,
    pub evictions: u64,
    pub entries: u64,
    /// Bytes held now.
    pub bytes: u64,
    /// The budget.
    pub capacity_bytes: u64,
}

impl CacheStats {
    /// Hits / (hits + misses), 0 when unused.
    pub fn hit_rate(&self) -> f64 {
        let total = self.hits + self.misses;
        if total == 0 {
            0.0
        } else {
            self.hits as f64 / total as f64
        }
    }
}

struct Entry<V> {
    value: Arc<V>,
    bytes: usize,
    tick: u64,
}

struct Shard<K, V> {
    map: HashMap<K, Entry<V>>,
    /// Last use of each entry, oldest first.
    order: BTreeMap<u64, K>,
    bytes: usize,
    tick: u64,
}

/// The cache; `V` is shared out as `Arc<V>`.
pub(crate) struct ByteCache<K, V> {
    shards: Vec<Mutex<Shard<K, V>>>,
    shard_budget: usize,
    hasher: std::hash::RandomState,
    /// Evicted values no one else held, for reuse by the next miss.
    spares: Mutex<Vec<V>>,
    hits: AtomicU64,
    misses: AtomicU64,
    evictions: AtomicU64,
}

impl<K: Hash + Eq + Copy, V> ByteCache<K, V> {
    /// A cache holding at most `budget` bytes (0 caches nothing).
    pub(crate) fn new(budget: usize) -> Self {
        ByteCache {
            shards: (0..SHARDS)
                .map(|_| {
                    Mutex::new(Shard {
                        map: HashMap::new(),
                        order: BTreeMap::new(),
                        bytes: 0,
                        tick: 0,
                    })
                })
                .collect(),
            shard_budget: budget / SHARDS,
            hasher: std::hash::RandomState::new(),
            spares: Mutex::new(Vec::new()),
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
            evictions: AtomicU64::new(0),
        }
    }

    fn shard(&self, key: &K) -> &Mutex<Shard<K, V>> {
        let i = self.hasher.hash_one(key) as usize % SHARDS;
        &self.shards[i]
    }

    /// The cached value of `key`, counting a hit or a miss.
    pub(crate) fn get(&self, key: &K) -> Option<Arc<V>> {
        let mut shard = self.shard(key).lock().unwrap_or_else(|e| e.into_inner());
        shard.tick += 1;
        let tick = shard.tick;
        let found = match shard.map.get_mut(key) {
            Some(entry) => {
                let old = std::mem::replace(&mut entry.tick, tick);
                Some((old, entry.value.clone()))
            }
            None => None,
        };
        match found {
            Some((old, value)) => {
                shard.order.remove(&old);
                shard.order.insert(tick, *key);
                self.hits.fetch_add(1, Ordering::Relaxed);
                Some(value)
            }
            None => {
                self.misses.fetch_add(1, Ordering::Relaxed);
                None
            }
        }
    }

    /// Stores `value` (of `bytes` bytes) under `key`, evicting the least recently used
    /// entries to stay within budget; returns the value now cached under `key` (an
    /// earlier one if another thread got there first).
    pub(crate) fn insert(&self, key: K, value: Arc<V>, bytes: usize) -> Arc<V> {
        if bytes > self.shard_budget {
            return value;
        }
        let mut guard = self.shard(&key).lock().unwrap_or_else(|e| e.into_inner());
        let shard = &mut *guard;
        if let Some(existing) = shard.map.get(&key) {
            return existing.value.clone();
        }
        while shard.bytes + bytes > self.shard_budget {
            let Some((_, old_key)) = shard.order.pop_first() else {
                break;
            };
            if let Some(old) = shard.map.remove(&old_key) {
                shard.bytes -= old.bytes;
                self.evictions.fetch_add(1, Ordering::Relaxed);
                if let Ok(value) = Arc::try_unwrap(old.value) {
                    let mut spares = self.spares.lock().unwrap_or_else(|e| e.into_inner());
                    if spares.len() < SPARES {
                        spares.push(value);
                    }
                }
            }
        }
        shard.tick += 1;
        let tick = shard.tick;
        shard.order.insert(tick, key);
        shard.bytes += bytes;
        shard.map.insert(
            key,
            Entry {
                value: value.clone(),
                bytes,
                tick,
            },
        );
        value
    }

    /// An evicted value to overwrite (its allocation reused), if one is spare.
    pub(crate) fn take_spare(&self) -> Option<V> {
        self.spares.lock().unwrap_or_else(|e| e.into_inner()).pop()
    }

    /// The cached value, or `make()`'s (computed outside the lock, then stored).
    pub(crate) fn get_or_try_insert(
        &self,
        key: K,
        bytes_of: impl FnOnce(&V) -> usize,
        make: impl FnOnce() -> Result<V>,
    ) -> Result<Arc<V>> {
        if let Some(v) = self.get(&key) {
            return Ok(v);
        }
        let value = make()?;
        let bytes = bytes_of(&value);
        Ok(self.insert(key, Arc::new(value), bytes))
    }

    /// Bytes held now.
    pub(crate) fn bytes(&self) -> usize {
        self.shards
            .iter()
            .map(|s| s.lock().unwrap_or_else(|e| e.into_inner()).bytes)
            .sum()
    }

    pub(crate) fn stats(&self) -> CacheStats {
        let (mut entries, mut bytes) = (0, 0);
        for s in &self.shards {
            let s = s.lock().unwrap_or_else(|e| e.into_inner());
            entries += s.map.len() as u64;
            bytes += s.bytes as u64;
        }
        CacheStats {
            hits: self.hits.load(Ordering::Relaxed),
            misses: self.misses.load(Ordering::Relaxed),
            evictions: self.evictions.load(Ordering::Relaxed),
            entries,
            bytes,
            capacity_bytes: (self.shard_budget * SHARDS) as u64,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stays_within_budget_and_evicts_least_recently_used() {
        // One shard's budget is 1/8 of the total: 100 bytes per shard here.
        let cache: ByteCache<u32, u32> = ByteCache::new(800);
        for k in 0..1000u32 {
            cache.insert(k, Arc::new(k), 30);
            assert!(cache.bytes() <= 800);
        }
        let s = cache.stats();
        assert!(s.entries <= 8 * 3, "{s:?}");
        assert!(s.evictions >= 1000 - 24, "{s:?}");
        // The most recent keys survive; the oldest are gone.
        assert!(cache.get(&999).is_some());
        assert!(cache.get(&0).is_none());
        let s = cache.stats();
        assert_eq!((s.hits, s.misses), (1, 1));
        assert_eq!(s.hit_rate(), 0.5);
    }

    #[test]
    fn a_recent_get_protects_an_entry_from_eviction() {
        // Everything in one shard's worth: use keys until two share a shard with `a`.
        let cache: ByteCache<u32, u32> = ByteCache::new(8 * 100);
        cache.insert(0, Arc::new(0), 40);
        let mut same: Vec<u32> = Vec::new();
        let target = cache.hasher.hash_one(0u32) as usize % SHARDS;
        let mut k = 1;
        while same.len() < 2 {
            if cache.hasher.hash_one(k) as usize % SHARDS == target {
                same.push(k);
            }
            k += 1;
        }
        cache.insert(same[0], Arc::new(1), 40);
        assert!(cache.get(&0).is_some()); // 0 is now the most recent
        cache.insert(same[1], Arc::new(2), 40); // evicts same[0], not 0
        assert!(cache.get(&0).is_some());
        assert!(cache.get(&same[0]).is_none());
    }

    #[test]
    fn evicted_values_no_one_holds_are_spares() {
        let cache: ByteCache<u32, Vec<u8>> = ByteCache::new(8 * 100);
        let held = cache.insert(0, Arc::new(vec![1]), 100);
        for k in 1..200u32 {
            cache.insert(k, Arc::new(vec![2]), 100);
        }
        let mut spares = Vec::new();
        while let Some(v) = cache.take_spare() {
            spares.push(v);
        }
        assert!(!spares.is_empty() && spares.len() <= SPARES);
        assert!(
            spares.iter().all(|v| v == &[2]),
            "a held value is not a spare"
        );
        assert_eq!(*held, [1]);
    }

    #[test]
    fn oversized_values_are_returned_but_not_kept() {
        let cache: ByteCache<u8, Vec<u8>> = ByteCache::new(80);
        let v = cache
            .get_or_try_insert(1, |v| v.len(), || Ok(vec![0u8; 1000]))
            .unwrap();
        assert_eq!(v.len(), 1000);
        assert_eq!(cache.stats().entries, 0);
        let zero: ByteCache<u8, u8> = ByteCache::new(0);
        zero.insert(1, Arc::new(1), 1);
        assert!(zero.get(&1).is_none());
    }
}
