//! The control loop of the paper: the law, the plant it drives, and what can be proved about them.
//!
//! - [`law`]: the woofer-tweeter law (eqs. filterState2, wooferState, tweeterState), its
//!   strategies, and the folded form that simulation and real time both run;
//! - [`ranges`]: the allowed range of each loop parameter, shared by TOML, library and flags;
//! - [`plant`]: the woofer's lag β (eq. wooferLag) and the loop delay;
//! - [`stability`]: the closed-loop matrix T = F + G C (eq. overlapDynamics), its eigenvalues and
//!   their controllability;
//! - [`krylov`]: the same controllable spectrum by block Arnoldi on T's action, for large loops;
//! - [`response`]: step and frequency responses of a shared mode (the paper's Figure 3);
//! - [`stability_map`]: the controllable spectral radius over a grid of two loop parameters.

pub mod config;
pub mod krylov;
pub mod law;
pub mod plant;
pub mod ranges;
pub mod response;
pub mod stability;
pub mod stability_map;
