//! `ewam serve`: an openpi-compatible WebSocket policy server that batches
//! concurrent clients into one forward pass (SPEC section 10, and section 11
//! for pixels through `--vl` and `--bundle`).
//!
//! Layers, top down (each names only those below it):
//! - `transport/`: the accept loop and connection limits, the HTTP head
//!   (`/healthz`), the WebSocket sessions (the openpi protocol); it names
//!   nothing of the models and no other file imports it;
//! - [`Server`] (`server.rs`): the running server, its start-up, shutdown
//!   and [`Summary`];
//! - `backend/`: the only part that names the models: it opens the front
//!   ends, warms up the plans and runs the GPU worker ([`batch`], on
//!   [`crate::pipeline::FrontEnd`]);
//!   the transport hands it raw messages through its `Handle`, which checks
//!   them into validated requests ([`observation`], [`pixels`]), queues them
//!   and encodes the replies;
//! - [`InProcess`] (`in_process.rs`): the backend without the transport,
//!   for `import ewam`'s `Policy` (the same checks, batching and replies in
//!   the caller's process);
//! - `options.rs` ([`ServeOptions`]), `metadata.rs` (the metadata sent on
//!   connect) and [`wire`] (the msgpack-numpy format).

mod backend;
mod in_process;
mod metadata;
mod options;
mod server;
mod transport;
pub mod wire;

pub use self::backend::{batch, encode_reply, observation, pixels};
pub use self::in_process::InProcess;
pub use self::options::{
    timeout_seconds, ServeOptions, DEFAULT_IDLE_TIMEOUT, DEFAULT_MAX_CONNECTIONS,
    DEFAULT_MAX_TEXT_LEN, DEFAULT_READ_TIMEOUT, DEFAULT_VL_TOKENS, MAX_CONNECTIONS, MAX_TIMEOUT_S,
    MESSAGE_SLACK,
};
pub use self::server::{Server, Summary};
