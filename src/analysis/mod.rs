//! How the model routes attention, and the probe that measures it: the
//! routing analysis of `attention.allocation` ([`routing`]: allocation and
//! enrichment per stage, stability, the handoff), the same for every query
//! stream of `attention.allocation_queries` ([`queries`]), the probe's runs
//! and report files ([`probe`], behind `ewam probe`) and its pictures
//! ([`plot`]).

pub mod plot;
pub mod probe;
pub mod queries;
pub mod routing;
