//! The `extern "C"` functions of `csrc/c10d.cpp` and `csrc/nccl.cpp`. Each returns 0, or 1
//! with a NUL-terminated message in `err`; constructors return null on error.

use std::ffi::{c_char, c_void};
use torch_sys::C_tensor;

extern "C" {
    pub fn dc_store_connect(
        host: *const c_char,
        port: u16,
        is_server: bool,
        world: i32,
        timeout_ms: i64,
        err: *mut c_char,
        err_len: usize,
    ) -> *mut c_void;
    pub fn dc_store_free(store: *mut c_void);
    pub fn dc_store_set(
        store: *mut c_void,
        key: *const c_char,
        value: *const u8,
        len: usize,
        err: *mut c_char,
        err_len: usize,
    ) -> i32;
    pub fn dc_store_get(
        store: *mut c_void,
        key: *const c_char,
        out: *mut u8,
        cap: usize,
        len: *mut usize,
        err: *mut c_char,
        err_len: usize,
    ) -> i32;
    pub fn dc_gloo_new(
        store: *mut c_void,
        prefix: *const c_char,
        rank: i32,
        world: i32,
        timeout_ms: i64,
        err: *mut c_char,
        err_len: usize,
    ) -> *mut c_void;
    #[cfg(dualcot_nccl)]
    pub fn dc_nccl_new(
        store: *mut c_void,
        prefix: *const c_char,
        rank: i32,
        world: i32,
        timeout_ms: i64,
        err: *mut c_char,
        err_len: usize,
    ) -> *mut c_void;
    pub fn dc_group_free(group: *mut c_void);
    pub fn dc_all_reduce(
        group: *mut c_void,
        tensors: *const *mut C_tensor,
        n: usize,
        op: i32,
        err: *mut c_char,
        err_len: usize,
    ) -> i32;
    pub fn dc_broadcast(
        group: *mut c_void,
        tensors: *const *mut C_tensor,
        n: usize,
        root: i32,
        err: *mut c_char,
        err_len: usize,
    ) -> i32;
    pub fn dc_reduce(
        group: *mut c_void,
        tensor: *mut C_tensor,
        root: i32,
        op: i32,
        err: *mut c_char,
        err_len: usize,
    ) -> i32;
    pub fn dc_all_gather(
        group: *mut c_void,
        outputs: *const *mut C_tensor,
        world: usize,
        input: *mut C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> i32;
    pub fn dc_reduce_scatter(
        group: *mut c_void,
        output: *mut C_tensor,
        inputs: *const *mut C_tensor,
        world: usize,
        op: i32,
        err: *mut c_char,
        err_len: usize,
    ) -> i32;
    pub fn dc_barrier(
        group: *mut c_void,
        cuda_device: i32,
        err: *mut c_char,
        err_len: usize,
    ) -> i32;
}

/// Room for a C++ exception's message.
pub const ERR_LEN: usize = 4096;

/// The message the C++ side wrote into `buf`.
pub fn message(buf: &[u8]) -> String {
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).trim().to_string()
}
