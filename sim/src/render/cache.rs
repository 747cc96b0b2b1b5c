//! A bounded cache of rendered views keyed by (renderer, node, heading).
//!
//! The agent only ever stands on a graph node facing one of four headings, so a scene
//! has at most 4·nodes distinct views; once they are cached a step's vision is a copy.
//! The cache is bounded by bytes, evicts with the CLOCK algorithm (a second chance for
//! recently used views, close to least-recently-used at a fraction of the
//! bookkeeping), and is sharded by key so rayon workers rarely meet on one lock.
//! Views are kept behind `Arc`, so a hit copies outside the lock. Not for arbitrary
//! poses (`Renderer::render` with a free yaw is not cached).

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use crate::graph::{AgentState, NavGraph};
use crate::Result;

use super::{Renderer, ViewMut};

/// Bytes a shard is meant to hold at least, so one shard fits several large views.
const MIN_SHARD_BYTES: usize = 8 << 20;
const MAX_SHARDS: usize = 16;

/// (renderer id, node, heading).
type Key = (u64, u32, u8);

/// The outputs of one cached view (those that were asked for when it was rendered).
#[derive(Debug, Default)]
struct Entry {
    rgb: Option<Box<[u8]>>,
    depth: Option<Box<[f32]>>,
    semantic: Option<Box<[u8]>>,
}

impl Entry {
    fn bytes(&self) -> usize {
        self.rgb.as_ref().map_or(0, |v| v.len())
            + self.depth.as_ref().map_or(0, |v| v.len() * 4)
            + self.semantic.as_ref().map_or(0, |v| v.len())
            + std::mem::size_of::<Entry>()
    }

    /// Whether it holds every output `out` asks for.
    fn covers(&self, out: &ViewMut<'_>) -> bool {
        (out.rgb.is_none() || self.rgb.is_some())
            && (out.depth.is_none() || self.depth.is_some())
            && (out.semantic.is_none() || self.semantic.is_some())
    }

    /// The entry of the outputs in `out`, written into `spare`'s buffers where they fit
    /// (an evicted entry: reusing its allocation spares the page faults of a fresh one).
    fn filled_from(out: &ViewMut<'_>, spare: Option<Entry>) -> Entry {
        fn fill<T: Copy>(src: Option<&[T]>, old: Option<Box<[T]>>) -> Option<Box<[T]>> {
            let src = src?;
            match old {
                Some(mut b) if b.len() == src.len() => {
                    b.copy_from_slice(src);
                    Some(b)
                }
                _ => Some(Box::from(src)),
            }
        }
        let spare = spare.unwrap_or_default();
        Entry {
            rgb: fill(out.rgb.as_deref(), spare.rgb),
            depth: fill(out.depth.as_deref(), spare.depth),
            semantic: fill(out.semantic.as_deref(), spare.semantic),
        }
    }

    fn copy_into(&self, out: ViewMut<'_>) {
        if let (Some(dst), Some(src)) = (out.rgb, &self.rgb) {
            dst.copy_from_slice(src);
        }
        if let (Some(dst), Some(src)) = (out.depth, &self.depth) {
            dst.copy_from_slice(src);
        }
        if let (Some(dst), Some(src)) = (out.semantic, &self.semantic) {
            dst.copy_from_slice(src);
        }
    }
}

struct Slot {
    key: Key,
    entry: Arc<Entry>,
    /// CLOCK's reference bit: set on every hit, cleared as the hand passes.
    referenced: bool,
}

#[derive(Default)]
struct Shard {
    slots: Vec<Slot>,
    index: HashMap<Key, usize>,
    hand: usize,
    bytes: usize,
}

impl Shard {
    /// Evicts until `extra` more bytes fit under `cap`; returns the bytes freed and an
    /// evicted entry no one else holds, if any.
    fn make_room(&mut self, extra: usize, cap: usize) -> (usize, Option<Entry>) {
        let mut freed = 0;
        let mut spare = None;
        while self.bytes + extra > cap && !self.slots.is_empty() {
            if self.hand >= self.slots.len() {
                self.hand = 0;
            }
            if self.slots[self.hand].referenced {
                self.slots[self.hand].referenced = false;
                self.hand += 1;
                continue;
            }
            let gone = self.slots.swap_remove(self.hand);
            self.index.remove(&gone.key);
            if let Some(moved) = self.slots.get(self.hand) {
                self.index.insert(moved.key, self.hand);
            }
            let b = gone.entry.bytes();
            self.bytes -= b;
            freed += b;
            if spare.is_none() {
                spare = Arc::try_unwrap(gone.entry).ok();
            }
        }
        (freed, spare)
    }

    fn remove(&mut self, key: &Key) -> usize {
        let Some(i) = self.index.remove(key) else {
            return 0;
        };
        let gone = self.slots.swap_remove(i);
        if let Some(moved) = self.slots.get(i) {
            self.index.insert(moved.key, i);
        }
        let b = gone.entry.bytes();
        self.bytes -= b;
        b
    }
}

/// A bounded, thread-safe cache of rendered views (see the module doc).
pub struct ViewCache {
    shards: Vec<Mutex<Shard>>,
    shard_cap: usize,
    max_bytes: usize,
    bytes: AtomicUsize,
    hits: AtomicU64,
    misses: AtomicU64,
}

impl std::fmt::Debug for ViewCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (hits, misses) = self.stats();
        f.debug_struct("ViewCache")
            .field("max_bytes", &self.max_bytes)
            .field("bytes", &self.bytes())
            .field("hits", &hits)
            .field("misses", &misses)
            .finish()
    }
}

impl ViewCache {
    /// A cache holding at most `max_bytes` of views (0 caches nothing).
    pub fn new(max_bytes: usize) -> Self {
        let shards = (max_bytes / MIN_SHARD_BYTES).clamp(1, MAX_SHARDS);
        ViewCache {
            shards: (0..shards).map(|_| Mutex::new(Shard::default())).collect(),
            shard_cap: max_bytes / shards,
            max_bytes,
            bytes: AtomicUsize::new(0),
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
        }
    }

    fn shard(&self, key: &Key) -> &Mutex<Shard> {
        let h = crate::rng::mix_seed(key.0 ^ ((key.1 as u64) << 2 | key.2 as u64), 0x7669_6577);
        &self.shards[(h % self.shards.len() as u64) as usize]
    }

    /// Writes the view of `state` into `out`: a copy of the cached view when one holds
    /// every output asked for, else a fresh render (which is then cached). `graph` must
    /// be the navigation graph of the renderer's house: views are keyed by node id.
    pub fn view(
        &self,
        renderer: &Renderer,
        graph: &NavGraph,
        state: AgentState,
        mut out: ViewMut<'_>,
    ) -> Result<()> {
        out.check(renderer.camera())?;
        let key = (renderer.id(), state.node, state.heading % 4);
        let shard = self.shard(&key);
        let cached = {
            let mut s = shard.lock().unwrap_or_else(|e| e.into_inner());
            match s.index.get(&key).copied() {
                Some(i) if s.slots[i].entry.covers(&out) => {
                    s.slots[i].referenced = true;
                    Some(s.slots[i].entry.clone())
                }
                _ => None,
            }
        };
        if let Some(entry) = cached {
            self.hits.fetch_add(1, Ordering::Relaxed);
            entry.copy_into(out);
            return Ok(());
        }
        self.misses.fetch_add(1, Ordering::Relaxed);
        renderer.render_state(
            graph,
            state,
            ViewMut {
                rgb: out.rgb.as_deref_mut(),
                depth: out.depth.as_deref_mut(),
                semantic: out.semantic.as_deref_mut(),
            },
        )?;
        let size = std::mem::size_of::<Entry>()
            + out.rgb.as_ref().map_or(0, |v| v.len())
            + out.depth.as_ref().map_or(0, |v| v.len() * 4)
            + out.semantic.as_ref().map_or(0, |v| v.len());
        let mut s = shard.lock().unwrap_or_else(|e| e.into_inner());
        // Another worker may have cached this key meanwhile; the newer view replaces it.
        // Evicted bytes leave the count before the new ones join, so `bytes()` never
        // reads above the bound.
        let freed = s.remove(&key);
        self.bytes.fetch_sub(freed, Ordering::Relaxed);
        if size <= self.shard_cap {
            let (freed, spare) = s.make_room(size, self.shard_cap);
            self.bytes.fetch_sub(freed, Ordering::Relaxed);
            let entry = Entry::filled_from(&out, spare);
            debug_assert_eq!(entry.bytes(), size);
            let i = s.slots.len();
            s.slots.push(Slot {
                key,
                entry: Arc::new(entry),
                referenced: false,
            });
            s.index.insert(key, i);
            s.bytes += size;
            self.bytes.fetch_add(size, Ordering::Relaxed);
        }
        Ok(())
    }

    /// Bytes of views held now (never more than `max_bytes`).
    pub fn bytes(&self) -> usize {
        self.bytes.load(Ordering::Relaxed)
    }

    /// The byte bound given at construction.
    pub fn max_bytes(&self) -> usize {
        self.max_bytes
    }

    /// Hits and misses so far.
    pub fn stats(&self) -> (u64, u64) {
        (
            self.hits.load(Ordering::Relaxed),
            self.misses.load(Ordering::Relaxed),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::house::HouseConfig;
    use crate::render::{CameraConfig, View};
    use crate::scene::Scene;

    fn setup(resolution: u32) -> (Scene, Renderer) {
        let scene = Scene::generate(&HouseConfig::default(), 11).unwrap();
        let camera = CameraConfig {
            resolution,
            ..Default::default()
        };
        let renderer = Renderer::new(&scene.house, &camera).unwrap();
        (scene, renderer)
    }

    #[test]
    fn a_hit_returns_exactly_the_bytes_of_a_fresh_render() {
        let (scene, renderer) = setup(32);
        let cache = ViewCache::new(64 << 20);
        let camera = renderer.camera().clone();
        for node in [0, 5, 17] {
            for heading in 0..4 {
                let state = AgentState { node, heading };
                let mut fresh = View::new(&camera);
                renderer
                    .render_state(&scene.graph, state, fresh.as_mut())
                    .unwrap();
                let mut first = View::new(&camera);
                cache
                    .view(&renderer, &scene.graph, state, first.as_mut())
                    .unwrap();
                let mut again = View::new(&camera);
                again.rgb.fill(7);
                cache
                    .view(&renderer, &scene.graph, state, again.as_mut())
                    .unwrap();
                assert_eq!(first, fresh);
                assert_eq!(again, fresh, "node {node} heading {heading}");
            }
        }
        assert_eq!(cache.stats(), (12, 12));
        assert!(cache.bytes() >= 12 * 32 * 32 * 8);
    }

    #[test]
    fn a_cached_view_missing_an_output_is_rendered_again() {
        let (scene, renderer) = setup(16);
        let cache = ViewCache::new(1 << 20);
        let state = AgentState {
            node: 3,
            heading: 1,
        };
        let mut depth = vec![0f32; 256];
        let only_depth = ViewMut {
            depth: Some(&mut depth),
            ..Default::default()
        };
        cache
            .view(&renderer, &scene.graph, state, only_depth)
            .unwrap();
        let mut full = View::new(renderer.camera());
        cache
            .view(&renderer, &scene.graph, state, full.as_mut())
            .unwrap();
        assert_eq!(
            cache.stats(),
            (0, 2),
            "the depth-only view cannot serve rgb"
        );
        assert_eq!(full.depth, depth);
        let mut again = View::new(renderer.camera());
        cache
            .view(&renderer, &scene.graph, state, again.as_mut())
            .unwrap();
        assert_eq!(cache.stats(), (1, 2));
        assert_eq!(again, full);
    }

    #[test]
    fn the_byte_bound_holds_and_recent_views_survive_eviction() {
        let (scene, renderer) = setup(32);
        let one = 32 * 32 * 8 + std::mem::size_of::<Entry>();
        let cache = ViewCache::new(10 * one);
        let mut view = View::new(renderer.camera());
        let hot = AgentState {
            node: 0,
            heading: 0,
        };
        for node in 1..60 {
            cache
                .view(&renderer, &scene.graph, hot, view.as_mut())
                .unwrap();
            cache
                .view(
                    &renderer,
                    &scene.graph,
                    AgentState { node, heading: 2 },
                    view.as_mut(),
                )
                .unwrap();
            assert!(
                cache.bytes() <= 10 * one,
                "{} > {}",
                cache.bytes(),
                10 * one
            );
        }
        let (hits, misses) = cache.stats();
        assert_eq!(
            misses, 60,
            "the hot view was rendered once, the others once each"
        );
        assert_eq!(hits, 58);
        assert_eq!(cache.bytes(), 10 * one, "full, not emptied");
        // A view bigger than the whole cache is served but not kept.
        let tiny = ViewCache::new(100);
        tiny.view(&renderer, &scene.graph, hot, view.as_mut())
            .unwrap();
        assert_eq!(tiny.bytes(), 0);
    }

    #[test]
    fn threads_share_one_cache() {
        let (scene, renderer) = setup(16);
        let cache = ViewCache::new(256 << 20);
        // All threads walk the same 80 states, so they race for the same keys.
        let state = |i: u32| AgentState {
            node: i % 20,
            heading: ((i / 20) % 4) as u8,
        };
        std::thread::scope(|s| {
            for _ in 0..4 {
                let (cache, renderer, graph) = (&cache, &renderer, &scene.graph);
                s.spawn(move || {
                    let mut view = View::new(renderer.camera());
                    for i in 0..200u32 {
                        cache
                            .view(renderer, graph, state(i), view.as_mut())
                            .unwrap();
                    }
                });
            }
        });
        let (hits, misses) = cache.stats();
        assert_eq!(hits + misses, 800);
        assert!(
            (80..=320).contains(&misses),
            "{misses} misses for 80 distinct states"
        );
        let one = 16 * 16 * 8 + std::mem::size_of::<Entry>();
        assert_eq!(
            cache.bytes(),
            80 * one,
            "one entry per state, races replaced not duplicated"
        );
        let mut view = View::new(renderer.camera());
        for i in 0..80 {
            cache
                .view(&renderer, &scene.graph, state(i), view.as_mut())
                .unwrap();
        }
        assert_eq!(cache.stats(), (hits + 80, misses));
    }

    #[test]
    fn wrong_lengths_are_refused_before_anything_is_cached() {
        let (scene, renderer) = setup(16);
        let cache = ViewCache::new(1 << 20);
        let mut short = vec![0u8; 10];
        let out = ViewMut {
            semantic: Some(&mut short),
            ..Default::default()
        };
        let err = cache
            .view(
                &renderer,
                &scene.graph,
                AgentState {
                    node: 0,
                    heading: 0,
                },
                out,
            )
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("view.semantic") && err.contains("256"),
            "{err}"
        );
        assert_eq!(cache.stats(), (0, 0));
    }
}
