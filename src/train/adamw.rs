//! AdamW with the update of `candle_nn::AdamW`, whose moments are private: this one keeps them
//! by variable name so that a run can be saved and resumed exactly, and clips the global norm.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result};
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use candle_nn::{ParamsAdamW, VarMap};

struct Slot {
    name: String,
    var: Var,
    m: Var,
    v: Var,
}

pub struct AdamW {
    slots: Vec<Slot>,
    pub params: ParamsAdamW,
    /// Updates taken (the bias correction's t).
    pub step_t: usize,
}

impl AdamW {
    pub fn new(varmap: &VarMap, params: ParamsAdamW) -> Result<Self> {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("var map lock poisoned"))?;
        let mut slots: Vec<Slot> = data
            .iter()
            .map(|(name, var)| {
                Ok(Slot {
                    name: name.clone(),
                    var: var.clone(),
                    m: Var::zeros(var.shape(), var.dtype(), var.device())?,
                    v: Var::zeros(var.shape(), var.dtype(), var.device())?,
                })
            })
            .collect::<Result<_>>()?;
        slots.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(Self {
            slots,
            params,
            step_t: 0,
        })
    }

    /// One update with gradients scaled so their global L2 norm is at most `max_norm`;
    /// returns the norm before clipping.
    pub fn step(&mut self, grads: &GradStore, max_norm: f64) -> Result<f64> {
        let mut sq = 0f64;
        for slot in &self.slots {
            if let Some(g) = grads.get(&slot.var) {
                sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        let norm = sq.sqrt();
        let clip = (max_norm / (norm + 1e-6)).min(1.0);
        self.step_t += 1;
        let p = &self.params;
        let scale_m = 1.0 / (1.0 - p.beta1.powi(self.step_t as i32));
        let scale_v = 1.0 / (1.0 - p.beta2.powi(self.step_t as i32));
        for slot in &self.slots {
            let Some(g) = grads.get(&slot.var) else {
                continue;
            };
            let g = (g * clip)?;
            let m = ((slot.m.as_tensor() * p.beta1)? + (&g * (1.0 - p.beta1))?)?;
            let v = ((slot.v.as_tensor() * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?;
            let update = ((&m * scale_m)? / ((&v * scale_v)?.sqrt()? + p.eps)?)?;
            let theta =
                ((slot.var.as_tensor() * (1.0 - p.lr * p.weight_decay))? - (update * p.lr)?)?;
            slot.m.set(&m)?;
            slot.v.set(&v)?;
            slot.var.set(&theta)?;
        }
        Ok(norm)
    }

    /// The moments as `m.NAME` / `v.NAME`.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        for slot in &self.slots {
            tensors.insert(format!("m.{}", slot.name), slot.m.as_tensor().clone());
            tensors.insert(format!("v.{}", slot.name), slot.v.as_tensor().clone());
        }
        candle_core::safetensors::save(&tensors, path)
            .with_context(|| format!("cannot write {}", path.display()))
    }

    pub fn load(&mut self, path: &Path, step_t: usize) -> Result<()> {
        let tensors = candle_core::safetensors::load(path, self.slots[0].var.device())
            .with_context(|| format!("cannot read {}", path.display()))?;
        for slot in &self.slots {
            for (kind, var) in [("m", &slot.m), ("v", &slot.v)] {
                let key = format!("{kind}.{}", slot.name);
                var.set(
                    tensors
                        .get(&key)
                        .with_context(|| format!("{}: no {key}", path.display()))?,
                )?;
            }
        }
        self.step_t = step_t;
        Ok(())
    }
}
