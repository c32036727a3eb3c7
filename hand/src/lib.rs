//! The hand side of autograsp: the PSYONIC Ability Hand serial protocol,
//! a serial transport, a simulated hand on a pseudo-terminal, the temporal
//! ensemble, camera frame sources and the closed control loop.
#![warn(missing_docs)]

pub mod camera;
pub mod control;
pub mod dataset;
pub mod demo;
pub mod eval;
pub use autograsp_engine::ensemble;
pub mod protocol;
pub mod recording;
pub mod scene;
pub mod sim;
pub mod teleop;
pub mod transport;
