//! The model side of the server: the only part of it that names
//! `crate::models` (the rest names the model types it needs through the
//! re-exports here).

pub mod batch;
pub mod front;
pub mod observation;
pub mod pixels;

pub use crate::models::ewam::flow::{Rtc, RtcMode};
pub use crate::models::ewam::Config;
