//! Projected Gauss-Newton planner (spec sections 4-5).
