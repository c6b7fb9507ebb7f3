//! Helpers with no domain of their own, shared by every module: [`fs`] (files that appear
//! complete or not at all, and the temporaries of killed runs).
pub mod fs;
