//! Helpers with no domain of their own, shared by every module: [`fs`] (files that appear
//! complete or not at all, and the temporaries of killed runs) and [`rng`] (the one seeded
//! random generator).
pub mod fs;
pub mod rng;
