//! Every trainable parameter of a `VarStore` as a view into one contiguous buffer, and every
//! gradient as a view into a second one.
//!
//! Why: the network has ~120 small parameter tensors, and on a CPU each libtorch op costs
//! microseconds of dispatch whatever its size. A per-parameter AdamW (about ten ops per tensor,
//! twice per update) and per-parameter zeroing and Polyak averaging cost more than the maths;
//! on one flat buffer each is a handful of ops. The parameters keep their names, shapes and
//! modules: only their storage moves.
//!
//! Groups of name prefixes are laid out one after the other, so an optimiser over several
//! adjacent groups (the critic's `critic + encoder/backbone`, the actor's
//! `encoder/backbone + actor/predictor`) is one contiguous slice.

use tch::{nn, Kind, Tensor};

/// The flat layout of a `VarStore`'s trainable parameters.
#[derive(Debug)]
pub struct FlatParams {
    values: Tensor,
    grads: Option<Tensor>,
    /// `(offset, length)` of each group, in the order given.
    groups: Vec<(i64, i64)>,
    /// Parameter names.
    names: std::collections::BTreeSet<String>,
}

impl FlatParams {
    /// Moves the parameters of `vs` whose names start with one of a group's prefixes into one
    /// buffer, group after group (by name within a group). With `with_grads`, the gradients
    /// become views into a second buffer that backward passes accumulate into. Parameters in no
    /// group are an error, so none can silently miss its optimiser.
    pub fn new(vs: &nn::VarStore, groups: &[&[&str]], with_grads: bool) -> Result<Self, String> {
        let mut vars: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let group_of = |name: &str| {
            groups
                .iter()
                .position(|prefixes| prefixes.iter().any(|p| name.starts_with(p)))
        };
        let mut ordered: Vec<Vec<(String, Tensor)>> = groups.iter().map(|_| Vec::new()).collect();
        for (name, t) in vars {
            let g = group_of(&name)
                .ok_or_else(|| format!("parameter `{name}` belongs to no optimiser group"))?;
            ordered[g].push((name, t));
        }
        let total: i64 = ordered
            .iter()
            .flatten()
            .map(|(_, t)| t.numel() as i64)
            .sum();
        let device = vs.device();
        let values = Tensor::zeros([total], (Kind::Float, device));
        let grads = with_grads.then(|| Tensor::zeros([total], (Kind::Float, device)));
        let mut spans = Vec::with_capacity(groups.len());
        let mut names = std::collections::BTreeSet::new();
        let mut offset = 0i64;
        for group in &ordered {
            let start = offset;
            for (name, param) in group {
                if param.kind() != Kind::Float {
                    return Err(format!("parameter `{name}` is not f32"));
                }
                let n = param.numel() as i64;
                let shape = param.size();
                let view = values.narrow(0, offset, n).view(shape.as_slice());
                tch::no_grad(|| view.shallow_clone().copy_(param));
                let mut param = param.shallow_clone();
                param.set_data(&view);
                if let Some(grads) = &grads {
                    install_grad(
                        &mut param,
                        &grads.narrow(0, offset, n).view(shape.as_slice()),
                    );
                }
                names.insert(name.clone());
                offset += n;
            }
            spans.push((start, offset - start));
        }
        Ok(Self {
            values,
            grads,
            groups: spans,
            names,
        })
    }

    /// All parameter values, `[P]`.
    pub fn values(&self) -> &Tensor {
        &self.values
    }

    /// Whether the parameter `name` lives in the flat buffer.
    pub fn contains(&self, name: &str) -> bool {
        self.names.contains(name)
    }

    /// The values and gradients of groups `first..=last`, as one contiguous slice each.
    pub fn span(&self, first: usize, last: usize) -> (Tensor, Tensor) {
        let start = self.groups[first].0;
        let end = self.groups[last].0 + self.groups[last].1;
        let grads = self
            .grads
            .as_ref()
            .expect("a layout made with gradients")
            .narrow(0, start, end - start);
        (self.values.narrow(0, start, end - start), grads)
    }

    /// Scales every gradient down so their global L2 norm is at most `max`; returns the norm
    /// before clipping.
    pub fn clip_grad_norm(&self, max: f64) -> f64 {
        match &self.grads {
            Some(grads) => crate::optim::scale_to_norm(grads, max, 1e-6),
            None => 0.0,
        }
    }

    /// Clears every gradient (one op).
    pub fn zero_grad(&self) {
        if let Some(grads) = &self.grads {
            let _ = grads.shallow_clone().zero_();
        }
    }
}

/// Makes `param.grad` a view into `slot`. Autograd accumulates into a defined gradient in place
/// when it is not building a graph of the backward pass itself, which is what keeps the
/// gradients inside the flat buffer; a unit test checks that it does.
fn install_grad(param: &mut Tensor, slot: &Tensor) {
    if !param.grad().defined() {
        // A zero backward defines the gradient tensor, which then takes the slot's storage.
        (param.shallow_clone() * 0.0).sum(Kind::Float).backward();
    }
    param.grad().set_data(slot);
    let _ = param.grad().zero_();
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn parameters_and_gradients_live_in_the_buffers() {
        let vs = nn::VarStore::new(Device::Cpu);
        let root = vs.root();
        let a = nn::linear(&root / "critic" / "l", 3, 2, Default::default());
        let b = nn::linear(&root / "actor" / "l", 2, 1, Default::default());
        let before = Tensor::ones([4, 3], (Kind::Float, Device::Cpu))
            .apply(&a)
            .apply(&b);
        let flat = FlatParams::new(&vs, &[&["critic"], &["actor"]], true).unwrap();
        assert_eq!(flat.values().size(), [3 * 2 + 2 + 2 + 1]);
        // The modules still compute the same function from the moved storage.
        let x = Tensor::ones([4, 3], (Kind::Float, Device::Cpu));
        let after = x.apply(&a).apply(&b);
        assert_eq!(before, after);
        // Writing the buffer changes the module, and backward fills the gradient buffer.
        let (values, grads) = flat.span(1, 1);
        let _ = tch::no_grad(|| values.shallow_clone().fill_(0.5));
        assert_eq!(b.ws.double_value(&[0, 0]), 0.5);
        x.apply(&a).apply(&b).sum(Kind::Float).backward();
        let expected = Tensor::cat(
            &[
                b.bs.as_ref().unwrap().grad().view([-1]),
                b.ws.grad().view([-1]),
            ],
            0,
        );
        assert_eq!(grads, expected);
        assert!(grads.abs().sum(Kind::Float).double_value(&[]) > 0.0);
        // A second backward accumulates in place; zeroing clears every gradient at once.
        let once = flat.span(0, 1).1.copy();
        x.apply(&a).apply(&b).sum(Kind::Float).backward();
        assert_eq!(flat.span(0, 1).1, &once * 2.0);
        flat.zero_grad();
        assert_eq!(a.ws.grad().abs().sum(Kind::Float).double_value(&[]), 0.0);
    }

    #[test]
    fn a_parameter_outside_every_group_is_an_error() {
        let vs = nn::VarStore::new(Device::Cpu);
        let _ = nn::linear(vs.root() / "stray", 2, 2, Default::default());
        let err = FlatParams::new(&vs, &[&["critic"]], true).unwrap_err();
        assert!(err.contains("stray"), "{err}");
    }
}
