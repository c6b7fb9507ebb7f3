//! The start-up of the binaries that run tensor work on data files (`fram-train`, `fram-eval`):
//! [`prepare_process`], called first thing in `main`.

/// Sets the process up before any thread starts (each step changes the environment or the
/// allocator, which is only safe while the process has one thread): candle's thread count from
/// the environment, not from `/proc/cpuinfo` on every matmul
/// ([`fix_thread_count`](crate::model::threads::fix_thread_count)); tensor buffers reused instead
/// of mmapped and page-faulted afresh ([`keep_freed_memory`](crate::model::heap::keep_freed_memory));
/// no HDF5 file locking ([`disable_hdf5_file_locking`](super::disable_hdf5_file_locking)).
pub fn prepare_process() {
    crate::model::threads::fix_thread_count();
    crate::model::heap::keep_freed_memory();
    super::disable_hdf5_file_locking();
}
