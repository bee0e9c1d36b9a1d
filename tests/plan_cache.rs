//! The engine's plan cache is bounded: beyond `MAX_PLANS` the least recently
//! used plan that no caller holds is dropped, and a held plan never is.

mod common;

use ewam::models::ewam::engine::MAX_PLANS;
use ewam::models::ewam::WeightFile;
use ewam::{Engine, PlanShape};

#[test]
fn plan_cache_keeps_at_most_max_plans_and_never_drops_a_held_one() {
    let Some(_) = common::ctx() else { return };
    let file = WeightFile::open(common::files::tiny_weights()).unwrap();
    let engine = Engine::new(ewam::Context::new().unwrap(), &file, false).unwrap();
    let shape = |n: usize| PlanShape {
        batch: 1,
        vl_tokens: n,
        text_len: 0,
        max_steps: ewam::DEFAULT_MAX_STEPS,
    };
    // Held for the whole test: the oldest plan, which must survive.
    let held = engine.plan(shape(1), Default::default()).unwrap();
    for n in 2..=MAX_PLANS + 8 {
        engine.plan(shape(n), Default::default()).unwrap();
        assert!(
            engine.plan_count() <= MAX_PLANS,
            "{} plans after {n}",
            engine.plan_count()
        );
    }
    assert_eq!(engine.plan_count(), MAX_PLANS);
    let again = engine.plan(shape(1), Default::default()).unwrap();
    assert!(
        std::sync::Arc::ptr_eq(&held, &again),
        "the held plan was dropped and rebuilt"
    );
}
