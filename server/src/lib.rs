//! vips gRPC server: serves the pose-space model over `vips.v1.PoseSpace`.
//!
//! Data flows one way through the modules: [`proto`] messages are validated by [`convert`] into
//! [`request`] types; [`service`] resolves rigs through [`store`], runs jobs on the model thread
//! ([`worker`]) and renders poses ([`output`]); [`edge`] maps every error to a gRPC status.
//! [`run`] assembles the server with health, reflection, [`metrics`], auth and TLS.

pub mod config;
pub mod convert;
pub mod edge;
pub mod health;
pub mod logging;
pub mod metrics;
pub mod output;
pub mod proto;
pub mod request;
pub mod run;
pub mod service;
pub mod store;
pub mod worker;
