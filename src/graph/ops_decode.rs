//! Graph ops of greedy decoding (SPEC section 12): the argmax over a
//! vocabulary ([`Argmax`], [`argmax_gpu`]) and the stop rule that masks
//! samples past their end ([`GreedyStep`], [`greedy_step_gpu`]), so every
//! token of a loop records into the same submission.
//!
//! ```ignore
//! g.op(Argmax::new("argmax", &logits, &ids).rows(b, vocab));
//! g.op(GreedyStep::new("stop", &ids, &ends, &state).dims(b, max_tokens).step(j));
//! ```

use ewam_kernels::argmax::{argmax_gpu, ArgmaxArgs};
use ewam_kernels::greedy::{greedy_step_gpu, GreedyArgs};
use ewam_kernels::{Dispatch, Result};

use super::kernel::{binds, require, Kernel};
use super::recorder::Val;
use super::resolve::Env;
use crate::context::Context;

/// `ids[r]` = the lowest id of a largest logit of row `r` of `x [rows, vocab]`.
#[derive(Debug, Clone)]
pub struct Argmax {
    label: String,
    x: Val,
    ids: Val,
    rows: usize,
    vocab: usize,
}

impl Argmax {
    pub fn new(label: &str, x: &Val, ids: &Val) -> Argmax {
        Argmax {
            label: label.into(),
            x: x.clone(),
            ids: ids.clone(),
            rows: 0,
            vocab: 0,
        }
    }
    pub fn rows(mut self, rows: usize, vocab: usize) -> Self {
        self.rows = rows;
        self.vocab = vocab;
        self
    }
}

impl Kernel for Argmax {
    binds!(x, ids);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        require("argmax_rows", &self.label, &[(self.rows == 0, "rows")])?;
        let [x, ids] = env.ts([&self.x, &self.ids])?;
        let a = ArgmaxArgs {
            x: &x,
            x_ld: self.vocab,
            out: &ids,
            rows: self.rows,
            vocab: self.vocab,
        };
        Ok(vec![argmax_gpu(ctx, &a)?])
    }
}

/// Step `step` of the stop rule on `state` (tokens, lengths, done flags of
/// `batch` samples of `max_tokens`) from this step's `ids`.
#[derive(Debug, Clone)]
pub struct GreedyStep {
    label: String,
    ids: Val,
    ends: Val,
    state: Val,
    batch: usize,
    max_tokens: usize,
    step: usize,
}

impl GreedyStep {
    pub fn new(label: &str, ids: &Val, ends: &Val, state: &Val) -> GreedyStep {
        GreedyStep {
            label: label.into(),
            ids: ids.clone(),
            ends: ends.clone(),
            state: state.clone(),
            batch: 0,
            max_tokens: 0,
            step: 0,
        }
    }
    pub fn dims(mut self, batch: usize, max_tokens: usize) -> Self {
        self.batch = batch;
        self.max_tokens = max_tokens;
        self
    }
    pub fn step(mut self, j: usize) -> Self {
        self.step = j;
        self
    }
}

impl Kernel for GreedyStep {
    binds!(ids, ends, state);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        require("greedy_step", &self.label, &[(self.batch == 0, "dims")])?;
        let [ids, ends, state] = env.ts([&self.ids, &self.ends, &self.state])?;
        let a = GreedyArgs {
            ids: &ids,
            ends: &ends,
            state: &state,
            batch: self.batch,
            max_tokens: self.max_tokens,
            step: self.step,
        };
        Ok(vec![greedy_step_gpu(ctx, &a)?])
    }
}
