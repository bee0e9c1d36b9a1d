//! The graph executor: plans (buffers placed by liveness, bind groups built
//! once) and the per-call recording of all steps into one submission.

pub mod arena;
