//! Direct access to the values of a contiguous CPU `f32` tensor, for the few element-wise loops
//! (dropout masks, the optimiser step) that are cheaper written once in Rust than as a chain of
//! libtorch kernels, each a full pass over memory with its own dispatch (`docs/design-decisions.md`).

use tch::{Device, Kind, Tensor};

/// Whether `t` is a contiguous `f32` tensor in host memory, so [`values_mut`] applies.
pub fn is_host_f32(t: &Tensor) -> bool {
    t.device() == Device::Cpu && t.kind() == Kind::Float && t.is_contiguous()
}

/// The values of `t` as a mutable slice, or None when `t` is not [`is_host_f32`].
///
/// `&mut` ties the slice to this handle, but tensors share storage behind handles, hence:
///
/// # Safety
/// While the slice lives, nothing else may read or write `t`'s memory: no other slice of an
/// overlapping tensor, no libtorch op on a tensor sharing its storage, and `t` must not be
/// resized or freed.
pub unsafe fn values_mut(t: &mut Tensor) -> Option<&mut [f32]> {
    if !is_host_f32(t) {
        return None;
    }
    let n = t.numel();
    if n == 0 {
        return Some(&mut []);
    }
    let ptr = t.data_ptr() as *mut f32;
    // SAFETY: a contiguous f32 CPU tensor of `n` elements starts at `data_ptr` (the storage
    // offset included); exclusivity is the caller's promise.
    Some(unsafe { std::slice::from_raw_parts_mut(ptr, n) })
}

/// The values of `t` as a slice, or None when `t` is not [`is_host_f32`].
///
/// # Safety
/// While the slice lives, nothing may write `t`'s memory (no [`values_mut`] of a tensor sharing
/// its storage, no in-place libtorch op on one), and `t` must not be resized or freed.
pub unsafe fn values(t: &Tensor) -> Option<&[f32]> {
    if !is_host_f32(t) {
        return None;
    }
    let n = t.numel();
    if n == 0 {
        return Some(&[]);
    }
    let ptr = t.data_ptr() as *const f32;
    // SAFETY: as in `values_mut`; the caller promises no writer.
    Some(unsafe { std::slice::from_raw_parts(ptr, n) })
}
