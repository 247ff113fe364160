//! Parameters by name: the fixed walk order of a module's parameters, their HF names and
//! on-disk layout, and moving values and gradients in and out of a burn module.
//!
//! The walk order (declaration order, as burn's `ModuleVisitor` goes) is the same in every
//! process, so it doubles as the gradient bucket layout of the all-reduce.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{Int, Tensor, TensorData};

use crate::{Error, Result};

/// How a parameter is laid out on disk relative to burn's in-memory layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DiskLayout {
    /// Same shape and order.
    Same,
    /// A linear weight: burn keeps [d_in, d_out], HF files keep [d_out, d_in].
    Transposed,
}

/// One parameter in walk order.
#[derive(Clone, Debug)]
pub struct ParamSpec {
    /// HF-style dotted name (`model.layers.0.mlp.up_proj.weight`).
    pub name: String,
    /// Shape in burn's layout.
    pub shape: Vec<usize>,
    pub id: ParamId,
    pub layout: DiskLayout,
    /// Whether AdamW weight decay applies (not to norms and biases).
    pub decay: bool,
}

impl ParamSpec {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Shape as stored in files.
    pub fn disk_shape(&self) -> Vec<usize> {
        match self.layout {
            DiskLayout::Same => self.shape.clone(),
            DiskLayout::Transposed => vec![self.shape[1], self.shape[0]],
        }
    }
}

/// All parameters of a model in walk order.
#[derive(Clone, Debug)]
pub struct ParamTable {
    pub specs: Vec<ParamSpec>,
}

impl ParamTable {
    /// Walk `module` and record every float parameter.
    pub fn of<B: Backend, M: Module<B>>(module: &M) -> Self {
        let mut walker = TableWalker { path: Vec::new(), specs: Vec::new() };
        module.visit(&mut walker);
        ParamTable { specs: walker.specs }
    }

    pub fn len(&self) -> usize {
        self.specs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.specs.is_empty()
    }

    /// Total number of scalar parameters.
    pub fn numel(&self) -> usize {
        self.specs.iter().map(ParamSpec::numel).sum()
    }

    /// Index of a parameter by name.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.specs.iter().position(|s| s.name == name)
    }
}

struct TableWalker {
    path: Vec<String>,
    specs: Vec<ParamSpec>,
}

impl<B: Backend> ModuleVisitor<B> for TableWalker {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let name = self.path.join(".");
        let shape = param.lazy_shape().dims::<D>().to_vec();
        let leaf = self.path.last().map(String::as_str).unwrap_or("");
        let is_norm = self.path.iter().any(|p| p.contains("norm"));
        let layout = if D == 2 && leaf == "weight" && !name.ends_with("embed_tokens.weight") {
            DiskLayout::Transposed
        } else {
            DiskLayout::Same
        };
        let decay = !(is_norm || leaf == "bias");
        self.specs.push(ParamSpec { name, shape, id: param.id, layout, decay });
    }
}

/// A parameter (or optimizer moment) on the host, in the file layout.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Every parameter's values on the host in burn layout, walk order.
pub fn module_values<B: Backend, M: Module<B>>(module: &M) -> Vec<Vec<f32>> {
    let mut out = Exporter { values: Vec::new(), keep: None, index: 0 };
    module.visit(&mut out);
    out.values
}

/// Copy every parameter to the host in file layout (HF names and shapes).
pub fn export_params<B: Backend, M: Module<B>>(module: &M, table: &ParamTable) -> Vec<HostTensor> {
    module_values(module).into_iter().zip(&table.specs).map(|(data, spec)| to_disk_layout(spec, data)).collect()
}

/// The host values of the parameters with `keep[i]` (walk order), skipping the others without
/// copying them: one rank's share of a checkpoint.
pub fn module_values_where<B: Backend, M: Module<B>>(module: &M, keep: &[bool]) -> Vec<Vec<f32>> {
    let mut out = Exporter { values: Vec::new(), keep: Some(keep.to_vec()), index: 0 };
    module.visit(&mut out);
    out.values
}

struct Exporter {
    values: Vec<Vec<f32>>,
    keep: Option<Vec<bool>>,
    index: usize,
}

impl<B: Backend> ModuleVisitor<B> for Exporter {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let wanted = self.keep.as_ref().is_none_or(|k| k.get(self.index).copied().unwrap_or(false));
        self.index += 1;
        if wanted {
            self.values.push(shared_tensor_to_vec(param.val()));
        }
    }
}

/// A float tensor in the backend's own float type from f32 host values.
///
/// The dtype is passed explicitly: otherwise burn takes the *device's* default dtype, which is
/// process-global and set by whichever backend touched the device first (an f32 test running
/// next to an f64 one silently turns the f64 model into f32).
pub fn float_tensor<B: Backend, const D: usize>(
    values: Vec<f32>,
    shape: [usize; D],
    device: &B::Device,
) -> Tensor<B, D> {
    Tensor::from_data(TensorData::new(values, shape).convert::<B::FloatElem>(), (device, float_dtype::<B>()))
}

/// The backend's own float dtype.
pub fn float_dtype<B: Backend>() -> burn::tensor::DType {
    <B::FloatElem as burn::tensor::Element>::dtype()
}

/// The float type arithmetic that must not lose small terms runs in: the backend's own, except
/// that half-precision types (bf16, f16) widen to f32. The loss, its reductions and the
/// optimizer's state and master weights use it; an f64 backend (finite-difference checks) stays f64.
pub fn wide_dtype(dtype: burn::tensor::DType) -> burn::tensor::DType {
    use burn::tensor::DType;
    match dtype {
        DType::BF16 | DType::F16 => DType::F32,
        other => other,
    }
}

/// `t` in [`wide_dtype`] of its own type; no op (and no autodiff node) when already wide.
pub fn widen<B: Backend, const D: usize>(t: Tensor<B, D>) -> Tensor<B, D> {
    let (from, to) = (t.dtype(), wide_dtype(t.dtype()));
    if from == to { t } else { t.cast(to) }
}

/// Zeros in the backend's own float type.
pub fn float_zeros<B: Backend, const D: usize>(shape: [usize; D], device: &B::Device) -> Tensor<B, D> {
    Tensor::zeros(shape, (device, float_dtype::<B>()))
}

/// An int tensor in the backend's own int type.
pub fn int_tensor<B: Backend, const D: usize>(
    values: Vec<i64>,
    shape: [usize; D],
    device: &B::Device,
) -> Tensor<B, D, Int> {
    let dtype = <B::IntElem as burn::tensor::Element>::dtype();
    Tensor::from_data(TensorData::new(values, shape).convert::<B::IntElem>(), (device, dtype))
}

/// A tensor's values as f32 in row-major order.
pub fn tensor_to_vec<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
    t.into_data().convert::<f32>().into_vec::<f32>().unwrap_or_default()
}

/// [`tensor_to_vec`] for a tensor that something else (a module, the optimizer) still holds.
///
/// The `* 1.0` (exact for every value, signed zeros included) gives a uniquely owned buffer:
/// burn-ndarray's `into_data` of a shared tensor falls back to a per-element iterator, 10–20×
/// slower than a copy — it made a 100 MB checkpoint pause take ~0.9 s. Fresh results (gradients,
/// loss sums) need no such pass, so the training step keeps using `tensor_to_vec`.
pub fn shared_tensor_to_vec<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
    tensor_to_vec(t * 1.0)
}

/// Rearrange burn-layout values into file layout.
pub fn to_disk_layout(spec: &ParamSpec, data: Vec<f32>) -> HostTensor {
    let data = match spec.layout {
        DiskLayout::Same => data,
        DiskLayout::Transposed => transpose(&data, spec.shape[0], spec.shape[1]),
    };
    HostTensor { name: spec.name.clone(), shape: spec.disk_shape(), data }
}

/// Rearrange file-layout values into burn layout, checking the shape.
pub fn from_disk_layout(spec: &ParamSpec, tensor: &HostTensor, location: &str) -> Result<Vec<f32>> {
    if tensor.shape != spec.disk_shape() {
        return Err(Error::format(
            location,
            format!("tensor {} has shape {:?}, the model needs {:?}", spec.name, tensor.shape, spec.disk_shape()),
        ));
    }
    Ok(match spec.layout {
        DiskLayout::Same => tensor.data.clone(),
        DiskLayout::Transposed => transpose(&tensor.data, spec.shape[1], spec.shape[0]),
    })
}

/// Row-major [rows, cols] → [cols, rows].
fn transpose(data: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0.0; data.len()];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = data[r * cols + c];
        }
    }
    out
}

/// Replace every parameter's value with `values[i]` (burn layout, walk order), keeping ids.
pub fn load_values<B: Backend, M: Module<B>>(module: M, values: Vec<Vec<f32>>) -> M {
    let mut loader = ValueLoader { values: values.into_iter() };
    module.map(&mut loader)
}

struct ValueLoader {
    values: std::vec::IntoIter<Vec<f32>>,
}

impl<B: Backend> ModuleMapper<B> for ValueLoader {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let (id, tensor, mapper) = param.consume();
        let Some(values) = self.values.next() else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let shape = tensor.shape();
        let device = tensor.device();
        let require_grad = tensor.is_require_grad();
        let dims: [usize; D] = shape.dims();
        let mut fresh = float_tensor::<B, D>(values, dims, &device);
        if require_grad {
            fresh = fresh.require_grad();
        }
        Param::from_mapped_value(id, fresh, mapper)
    }
}

/// Gradients of every parameter in walk order, flattened; a parameter without a gradient
/// (unused in this step) gets zeros so the bucket layout never changes.
pub fn gradients_in_order<B: AutodiffBackend, M: Module<B>>(
    module: &M,
    grads: &GradientsParams,
) -> Vec<Tensor<B::InnerBackend, 1>> {
    gradients_in_order_of_parts::<B, M>(module, std::slice::from_ref(grads))
}

/// The backward of `loss` through `module`'s one graph: [`gradients_in_order`] of its gradients.
pub fn backward_in_order<B: AutodiffBackend, M: burn::module::AutodiffModule<B>>(
    module: &M,
    loss: Tensor<B, 1>,
) -> Vec<Tensor<B::InnerBackend, 1>> {
    gradients_in_order::<B, M>(module, &GradientsParams::from_grads(loss.backward(), module))
}

/// [`gradients_in_order`] over gradients from several backward passes, each parameter's taken
/// from the first part that has it (`model::recompute`: every parameter is in one part).
pub fn gradients_in_order_of_parts<B: AutodiffBackend, M: Module<B>>(
    module: &M,
    parts: &[GradientsParams],
) -> Vec<Tensor<B::InnerBackend, 1>> {
    let mut collector = GradCollector::<B> { parts, out: Vec::new() };
    module.visit(&mut collector);
    collector.out
}

struct GradCollector<'a, B: AutodiffBackend> {
    parts: &'a [GradientsParams],
    out: Vec<Tensor<B::InnerBackend, 1>>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for GradCollector<'_, B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let n = param.lazy_shape().num_elements();
        let g = match self.parts.iter().find_map(|grads| grads.get::<B::InnerBackend, D>(param.id)) {
            Some(g) => g.reshape([n]),
            None => float_zeros([n], &param.lazy_device()),
        };
        self.out.push(g);
    }
}

/// Every parameter's current value on the inner backend, flattened, in walk order.
pub fn values_in_order<B: AutodiffBackend, M: Module<B>>(module: &M) -> Vec<Tensor<B::InnerBackend, 1>> {
    let mut collector = ValueCollector::<B> { out: Vec::new() };
    module.visit(&mut collector);
    collector.out
}

struct ValueCollector<B: AutodiffBackend> {
    out: Vec<Tensor<B::InnerBackend, 1>>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for ValueCollector<B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let n = param.lazy_shape().num_elements();
        self.out.push(param.val().inner().reshape([n]));
    }
}

/// Replace parameters with new inner-backend values (flattened, walk order); they become
/// trainable leaves again.
pub fn assign_in_order<B: AutodiffBackend, M: Module<B>>(module: M, values: Vec<Tensor<B::InnerBackend, 1>>) -> M {
    let mut assigner = Assigner::<B> { values: values.into_iter() };
    module.map(&mut assigner)
}

struct Assigner<B: AutodiffBackend> {
    values: std::vec::IntoIter<Tensor<B::InnerBackend, 1>>,
}

impl<B: AutodiffBackend> ModuleMapper<B> for Assigner<B> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let (id, tensor, mapper) = param.consume();
        let Some(flat) = self.values.next() else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let shape = tensor.shape();
        let fresh = Tensor::<B, D>::from_inner(flat.reshape(shape)).require_grad();
        Param::from_mapped_value(id, fresh, mapper)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transpose_inverts() {
        let a: Vec<f32> = (0..6).map(|x| x as f32).collect();
        let t = transpose(&a, 2, 3);
        assert_eq!(t, vec![0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
        assert_eq!(transpose(&t, 3, 2), a);
    }
}
