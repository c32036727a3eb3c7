//! The hand side of autograsp: the PSYONIC Ability Hand serial protocol,
//! a serial transport, a simulated hand on a pseudo-terminal and the
//! temporal ensemble that turns predicted action chunks into commands.
#![warn(missing_docs)]

pub mod ensemble;
pub mod protocol;
pub mod sim;
pub mod transport;
