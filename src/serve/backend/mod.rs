//! The model side of the server.

pub mod batch;
pub mod front;
pub mod observation;
pub mod pixels;
