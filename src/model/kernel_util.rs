//! Plumbing shared by the model's CPU custom ops (`batchnorm`, `bcast`, `bn_eval`, `conv`,
//! `pool`, `rowwise`, `skinny`).
//!
//! This module owns [`cpu_fwd!`](cpu_fwd), the `cpu_fwd` method of a candle `CustomOp2` /
//! `CustomOp3` impl written once: the trait's signature (a storage and a layout per input)
//! forwards the inputs, in order, as [`Input`]s to the op's inherent `fwd`, where the kernel
//! itself lives.
use candle_core::{CpuStorage, Layout};

/// One input of a CPU kernel: its storage and its layout.
pub(crate) type Input<'a> = (&'a CpuStorage, &'a Layout);

/// `cpu_fwd!(2)` inside `impl CustomOp2 for Op` (`cpu_fwd!(3)` inside `impl CustomOp3`): the
/// trait's `cpu_fwd`, calling `Op`'s inherent
/// `fn fwd(&self, [(s1, l1), (s2, l2)]: [Input; 2]) -> Result<(CpuStorage, Shape)>`.
macro_rules! cpu_fwd {
    (2) => {
        $crate::model::kernel_util::cpu_fwd!(@inputs s1 l1, s2 l2);
    };
    (3) => {
        $crate::model::kernel_util::cpu_fwd!(@inputs s1 l1, s2 l2, s3 l3);
    };
    (@inputs $($s:ident $l:ident),+) => {
        fn cpu_fwd(
            &self,
            $($s: &::candle_core::CpuStorage, $l: &::candle_core::Layout),+
        ) -> ::candle_core::Result<(::candle_core::CpuStorage, ::candle_core::Shape)> {
            self.fwd([$(($s, $l)),+])
        }
    };
}
pub(crate) use cpu_fwd;
