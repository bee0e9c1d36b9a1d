//! [`PlanCache`]: the resolved plans of a model, one per key (a shape),
//! built on first use and bounded by a capacity. Every engine keeps its
//! plans in one (EWAM's per plan shape and options, Qwen3-VL's per prompt
//! shape, the VAE's per image or latent size).
//!
//! Eviction: when an insertion takes the cache past its capacity, the least
//! recently used plans that no caller holds are dropped until it fits. A
//! plan is *in use* while a clone of its `Arc` lives outside the cache (a
//! caller running a call on it); such a plan is never dropped, so a caller
//! asking again gets the same plan. When every plan is in use, the cache
//! holds more than its capacity (the new plan is cached all the same) and
//! shrinks back at the insertions after the plans are released.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use crate::{Error, Result};

/// Plans keyed by `K`, shared as `Arc<P>` (usually `P = Mutex<Plan>`, which
/// each call locks); see the module documentation for the eviction rule.
pub struct PlanCache<K, P> {
    what: &'static str,
    capacity: AtomicUsize,
    /// Least recently used first.
    plans: Mutex<Vec<(K, Arc<P>)>>,
}

impl<K, P> std::fmt::Debug for PlanCache<K, P> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlanCache")
            .field("what", &self.what)
            .field("capacity", &self.capacity())
            .field("len", &self.len())
            .finish()
    }
}

impl<K, P> PlanCache<K, P> {
    /// Plans cached now.
    pub fn len(&self) -> usize {
        self.plans
            .lock()
            .map_or_else(|e| e.into_inner().len(), |p| p.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Plans kept when some are not in use.
    pub fn capacity(&self) -> usize {
        self.capacity.load(Ordering::Relaxed)
    }

    /// Raise the capacity to at least `n` (a front end that runs `n` plans
    /// of one model per call keeps them all); never lowers it.
    pub fn reserve(&self, n: usize) {
        self.capacity.fetch_max(n, Ordering::Relaxed);
    }
}

impl<K: PartialEq + Clone, P> PlanCache<K, P> {
    /// An empty cache of `capacity` plans (at least 1); `what` names it in
    /// errors ("VL", "VAE encoder", ...).
    pub fn new(what: &'static str, capacity: usize) -> Self {
        PlanCache {
            what,
            capacity: AtomicUsize::new(capacity.max(1)),
            plans: Mutex::new(Vec::new()),
        }
    }

    /// The plan of `key`, built by `build` when the cache has none (under
    /// the cache's lock: concurrent callers of one key build it once). A
    /// failed build caches nothing. Counts as a use of the plan.
    pub fn get_or_build(&self, key: &K, build: impl FnOnce() -> Result<P>) -> Result<Arc<P>> {
        let mut plans = self
            .plans
            .lock()
            .map_err(|_| Error::Internal(format!("{} plan cache lock poisoned", self.what)))?;
        if let Some(i) = plans.iter().position(|(k, _)| k == key) {
            let entry = plans.remove(i);
            let plan = entry.1.clone();
            plans.push(entry);
            return Ok(plan);
        }
        let plan = Arc::new(build()?);
        plans.push((key.clone(), plan.clone()));
        self.evict(&mut plans);
        Ok(plan)
    }

    /// Drop the least recently used plans no caller holds while over
    /// capacity.
    fn evict(&self, plans: &mut Vec<(K, Arc<P>)>) {
        while plans.len() > self.capacity() {
            match plans.iter().position(|(_, p)| Arc::strong_count(p) == 1) {
                Some(i) => drop(plans.remove(i)),
                None => break,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A cache of `u32` "plans" equal to their key; `built` counts builds.
    fn get(c: &PlanCache<u32, u32>, key: u32, built: &mut u32) -> Arc<u32> {
        c.get_or_build(&key, || {
            *built += 1;
            Ok(key)
        })
        .unwrap()
    }

    fn keys(c: &PlanCache<u32, u32>) -> Vec<u32> {
        c.plans.lock().unwrap().iter().map(|(k, _)| *k).collect()
    }

    #[test]
    fn a_hit_returns_the_same_plan_without_building() {
        let c = PlanCache::new("test", 2);
        let mut built = 0;
        let a = get(&c, 1, &mut built);
        let b = get(&c, 1, &mut built);
        assert!(Arc::ptr_eq(&a, &b));
        assert_eq!((built, c.len()), (1, 1));
    }

    #[test]
    fn evicts_the_least_recently_used() {
        let c = PlanCache::new("test", 3);
        let mut built = 0;
        for k in [1, 2, 3] {
            get(&c, k, &mut built);
        }
        // 1 is used again: 2 is now the least recently used.
        get(&c, 1, &mut built);
        get(&c, 4, &mut built);
        assert_eq!(keys(&c), vec![3, 1, 4]);
        get(&c, 5, &mut built);
        assert_eq!(keys(&c), vec![1, 4, 5]);
        assert_eq!(built, 5);
        // 2 was dropped: asking again builds it again.
        get(&c, 2, &mut built);
        assert_eq!((built, keys(&c)), (6, vec![4, 5, 2]));
    }

    #[test]
    fn never_drops_a_plan_in_use() {
        let c = PlanCache::new("test", 2);
        let mut built = 0;
        let held = get(&c, 1, &mut built);
        for k in 2..10 {
            get(&c, k, &mut built);
            assert_eq!(c.len(), 2);
        }
        // The oldest plan survived because it is held; the rest rotated.
        assert_eq!(keys(&c), vec![1, 9]);
        assert!(Arc::ptr_eq(&held, &get(&c, 1, &mut built)));
        assert_eq!(built, 9);
    }

    #[test]
    fn grows_past_capacity_while_every_plan_is_in_use() {
        let c = PlanCache::new("test", 2);
        let mut built = 0;
        let held: Vec<_> = (1..=4).map(|k| get(&c, k, &mut built)).collect();
        assert_eq!(c.len(), 4, "every plan is in use: none dropped");
        drop(held);
        // The next insertion drops the least recently used down to capacity.
        get(&c, 5, &mut built);
        assert_eq!(keys(&c), vec![4, 5]);
    }

    #[test]
    fn a_failed_build_caches_nothing() {
        let c: PlanCache<u32, u32> = PlanCache::new("test", 2);
        let e = c.get_or_build(&1, || Err(Error::Internal("no".into())));
        assert!(e.is_err());
        assert!(c.is_empty());
        assert_eq!(PlanCache::<u32, u32>::new("test", 0).capacity(), 1);
    }

    #[test]
    fn reserve_raises_the_capacity_and_never_lowers_it() {
        let c = PlanCache::new("test", 2);
        let mut built = 0;
        c.reserve(3);
        c.reserve(1);
        assert_eq!(c.capacity(), 3);
        for k in [1, 2, 3, 4] {
            get(&c, k, &mut built);
        }
        assert_eq!(keys(&c), vec![2, 3, 4]);
    }
}
