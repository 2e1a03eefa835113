//! # cavityplan core
//!
//! Predicts the cavity one laser shot cuts into a tissue surface and plans the
//! laser configuration that cuts a wanted cavity (Ma et al., arXiv 2305.01524;
//! the project's `spec/model.md` restates every equation).
//!
//! * [`depth`]: the depth model d = f(s), a one-hidden-layer tansig network in
//!   `mapminmax` transforms.
//! * [`kinematics`]: forward kinematics q_k = p_k + f(s_k) v_c of a configuration
//!   X = (p_c, v_c), its analytical Jacobian dq/dX and the Gauss-Newton products.
//! * [`volume`]: volumetric metrics on the laser incident plane.
//! * [`planner`]: projected Gauss-Newton planning of X under linear constraints,
//!   min_X sum_k |q_k(X) - q*_k|^2.
//! * [`resection`]: many shots on a height map: composed prediction with derivatives and the
//!   volumetric resection planner.
//! * [`surface`]: minimum-cost surface paths through OCT cost images (dynamic
//!   programming), the kernel of the robust surface detector.
//!
//! Units are millimetres; z points up, the beam vector points into the tissue.
//! The crate builds and tests without Python; the `python` feature adds the
//! `cavityplan._core` extension module.

// Index loops read like the maths in numerical kernels.
#![allow(clippy::needless_range_loop)]

pub mod depth;
pub mod error;
#[doc(hidden)]
pub mod fixtures;
pub mod kinematics;
pub mod planner;
pub mod resection;
pub mod surface;
pub mod volume;

#[cfg(feature = "python")]
mod python;

#[cfg(test)]
mod proptests;

pub use depth::DepthNet;
pub use error::{CoreError, Result};
pub use kinematics::{Cavity, Config, NormalEquations};

#[cfg(test)]
mod proptests_boundary;
