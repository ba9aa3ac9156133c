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
    let (ptr, n) = host_values(t)?;
    // SAFETY: `host_values`' span; exclusivity is the caller's promise.
    Some(unsafe { std::slice::from_raw_parts_mut(ptr, n) })
}

/// The values of `t` as a slice, or None when `t` is not [`is_host_f32`].
///
/// # Safety
/// While the slice lives, nothing may write `t`'s memory (no [`values_mut`] of a tensor sharing
/// its storage, no in-place libtorch op on one), and `t` must not be resized or freed.
pub unsafe fn values(t: &Tensor) -> Option<&[f32]> {
    let (ptr, n) = host_values(t)?;
    // SAFETY: `host_values`' span; the caller promises no writer.
    Some(unsafe { std::slice::from_raw_parts(ptr, n) })
}

/// Where an [`is_host_f32`] tensor's values start and how many there are: a contiguous f32 CPU
/// tensor of `n` elements starts at `data_ptr` (the storage offset included). An empty
/// tensor's may be null, so it gets a dangling, aligned pointer, as an empty slice needs.
fn host_values(t: &Tensor) -> Option<(*mut f32, usize)> {
    if !is_host_f32(t) {
        return None;
    }
    match t.numel() {
        0 => Some((std::ptr::NonNull::<f32>::dangling().as_ptr(), 0)),
        n => Some((t.data_ptr() as *mut f32, n)),
    }
}
