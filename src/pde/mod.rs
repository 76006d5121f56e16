//! Adaptive PDE discretisations on the tile tree: implicit viscosity (this file holds only the
//! viscosity half; the pressure half lives beside it).

pub mod viscosity;
