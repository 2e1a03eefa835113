//! Volumetric metrics on the laser incident plane (spec section 7).
