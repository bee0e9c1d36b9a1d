//! The network side of the server: the accept loop and its limits
//! ([`accept`]), the HTTP head before any WebSocket ([`http`]), the stream
//! under a WebSocket ([`stream`]) and the WebSocket session ([`session`]).
//! It names nothing of the models: it hands each message to the backend's
//! [`Handle`](super::backend::Handle) and sends back what it returns.

mod accept;
mod http;
mod session;
mod stream;
