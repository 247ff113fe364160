//! Where [`train`] runs: on the backend the config names (the CPU, or a GPU of this host in a
//! `cuda` build, in f32 or bf16), or as every rank of the job in threads of this process.

use super::report::{Silent, TrainObserver};
use super::{TrainOptions, TrainSummary, train};
use crate::collective::Collective;
use crate::config::JobConfig;
use crate::{Error, Result};

/// The CPU training backend (burn-ndarray with autodiff).
pub type CpuBackend = burn::backend::Autodiff<burn::backend::NdArray<f32>>;

/// [`train`] on the compute backend `cfg.cluster.backend` names: the CPU, or GPU
/// `device_index` of this host (`cuda`, in a build with the feature).
pub fn train_on_backend(
    cfg: &JobConfig,
    opts: &TrainOptions,
    device_index: usize,
    collective: &mut dyn Collective,
    observer: &mut dyn TrainObserver,
) -> Result<TrainSummary> {
    match cfg.cluster.backend {
        crate::config::Backend::Ndarray => train::<CpuBackend>(cfg, opts, &Default::default(), collective, observer),
        #[cfg(feature = "cuda")]
        crate::config::Backend::Cuda => {
            use burn::backend::{Autodiff, Cuda};
            let device = burn::backend::cuda::CudaDevice::new(device_index);
            match cfg.cluster.precision {
                crate::config::Precision::F32 => train::<Autodiff<Cuda>>(cfg, opts, &device, collective, observer),
                // The optimizer keeps f32 master weights and moments for this model (optim.rs).
                crate::config::Precision::Bf16 => {
                    train::<Autodiff<Cuda<burn::tensor::bf16, i32>>>(cfg, opts, &device, collective, observer)
                }
            }
        }
        #[cfg(not(feature = "cuda"))]
        crate::config::Backend::Cuda => {
            let _ = device_index;
            Err(Error::config("cluster.backend", "\"cuda\" needs a binary built with `--features cuda`"))
        }
    }
}

/// Single-process multi-worker mode: `cluster.world_size()` ranks as threads on the CPU backend,
/// joined by the `local` collective. Rank 0 runs on the calling thread and reports to `observer`.
pub fn train_local_group(
    cfg: &JobConfig,
    opts: &TrainOptions,
    observer: &mut dyn TrainObserver,
) -> Result<TrainSummary> {
    let world = cfg.cluster.world_size();
    let mut group =
        crate::collective::local::LocalCollective::group(world, cfg.cluster.collective_timeout()).into_iter();
    let Some(mut first) = group.next() else {
        return Err(Error::config("cluster.workers_per_node", "must be positive"));
    };
    std::thread::scope(|scope| {
        let others: Vec<_> = group
            .map(|mut c| scope.spawn(move || train::<CpuBackend>(cfg, opts, &Default::default(), &mut c, &mut Silent)))
            .collect();
        let summary = train::<CpuBackend>(cfg, opts, &Default::default(), &mut first, observer);
        // A failed rank makes its neighbours fail too; report rank 0's error first if it has one.
        drop(first);
        let mut failure = None;
        for (i, h) in others.into_iter().enumerate() {
            match h.join() {
                Ok(Ok(_)) => {}
                Ok(Err(e)) => failure = failure.or(Some(Error::Invalid(format!("rank {}: {e}", i + 1)))),
                Err(_) => failure = failure.or(Some(Error::Invalid(format!("rank {} panicked", i + 1)))),
            }
        }
        match (summary, failure) {
            (Ok(s), None) => Ok(s),
            (Err(e), _) => Err(e),
            (Ok(_), Some(e)) => Err(e),
        }
    })
}
