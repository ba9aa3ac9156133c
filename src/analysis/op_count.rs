//! How many libtorch operators a piece of work dispatches on this thread, and where the time of
//! the top-level ones goes, through libtorch's RecordFunction observer hooks (`op_count.cpp`,
//! compiled by this crate's build script). The hooks cost time of their own, so the counts come
//! from a separate pass, never from the timed one.

use std::ffi::{c_char, c_int, CStr};

extern "C" {
    fn tap_op_count_start() -> c_int;
    fn tap_op_count_stop();
    fn tap_op_count_all() -> u64;
    fn tap_op_count_len() -> usize;
    fn tap_op_count_name(i: usize) -> *const c_char;
    fn tap_op_count_calls(i: usize) -> u64;
    fn tap_op_count_seconds(i: usize) -> f64;
}

/// One top-level operator: its name, calls and inclusive seconds.
#[derive(Clone, Debug, PartialEq)]
pub struct TopOp {
    /// libtorch's name (`aten::addmm`, or an autograd node such as `AddmmBackward0`).
    pub name: String,
    /// Calls.
    pub calls: u64,
    /// Seconds inside it, the operators it called included.
    pub seconds: f64,
}

/// What [`count`] saw.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OpCounts {
    /// Every operator call, nested ones included.
    pub all_calls: u64,
    /// The top-level operators, most time first.
    pub top: Vec<TopOp>,
}

impl OpCounts {
    /// Top-level calls.
    pub fn top_calls(&self) -> u64 {
        self.top.iter().map(|o| o.calls).sum()
    }

    /// Seconds inside top-level operators.
    pub fn top_seconds(&self) -> f64 {
        self.top.iter().map(|o| o.seconds).sum()
    }
}

/// Runs `work` with the observer on; `None` when libtorch refused it.
pub fn count(work: impl FnOnce()) -> Option<OpCounts> {
    // SAFETY: the shim's functions touch only its own thread-local state and libtorch's
    // callback registry for this thread; names are copied out before the next start.
    unsafe {
        if tap_op_count_start() != 0 {
            return None;
        }
        work();
        tap_op_count_stop();
        let mut top: Vec<TopOp> = (0..tap_op_count_len())
            .map(|i| TopOp {
                name: CStr::from_ptr(tap_op_count_name(i))
                    .to_string_lossy()
                    .into_owned(),
                calls: tap_op_count_calls(i),
                seconds: tap_op_count_seconds(i),
            })
            .collect();
        top.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
        Some(OpCounts {
            all_calls: tap_op_count_all(),
            top,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Kind, Tensor};

    /// Three products and a sum are three top-level `aten::matmul`s (each dispatching more
    /// inside) and one `aten::sum`; work outside the observer is not counted.
    #[test]
    fn counts_what_the_work_dispatches_and_nothing_else() {
        let a = Tensor::ones([4, 4], (Kind::Float, tch::Device::Cpu));
        let _ = a.matmul(&a);
        let counts = count(|| {
            for _ in 0..3 {
                let _ = a.matmul(&a);
            }
            let _ = a.sum(Kind::Float);
        })
        .expect("the observer starts");
        let calls = |name: &str| {
            counts
                .top
                .iter()
                .find(|o| o.name == name)
                .map_or(0, |o| o.calls)
        };
        assert_eq!(calls("aten::matmul"), 3, "{counts:?}");
        assert_eq!(calls("aten::sum"), 1, "{counts:?}");
        assert_eq!(counts.top_calls(), 4, "{counts:?}");
        assert!(counts.all_calls > counts.top_calls(), "{counts:?}");
        let after = count(|| {}).expect("the observer starts");
        assert_eq!(after.all_calls, 0);
    }
}
