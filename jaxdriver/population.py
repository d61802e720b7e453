"""Populations of parameter sets: split evenly over the local JAX devices, members one
at a time on each (``map_population``), for the prediction and its Jacobian."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxdriver.closedloop import Prediction
from jaxdriver.experiment import PARAM_NAMES, DriverParams
from jaxdriver.simulate import PreparedExperiment, predict_experiment, prediction_jacobian


def map_population(fn, params, *args):
    """``fn(member, *args)`` for each member of a population (``params`` with a leading
    population axis on every leaf), results stacked along axis 0.

    The population is split evenly over the local devices (on the CPU one per core
    after ``jaxdriver.configure_cpu()``); on each device the members run one at a time
    (``lax.map``), not vmapped: vmapped, a ``while_loop`` runs every member to the
    slowest one's iteration count, a ``cond`` runs both branches (see
    ``predict_experiment``), and jaxlib 0.10's batched LAPACK kernels can deadlock
    XLA's CPU thread pool (``benchmarks/xla_cpu_deadlock.py``).
    ``args`` are shared by all members. Pure: jit and grad apply.
    """
    size = jax.tree.leaves(params)[0].shape[0]
    devices = jax.local_devices()[: max(1, min(len(jax.local_devices()), size))]
    per_device = -(-size // len(devices))
    pad = per_device * len(devices) - size
    if pad:  # copies of the last member fill the last device; dropped below
        params = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]),
                              params)

    def local(q, *a):
        return jax.lax.map(lambda m: fn(m, *a), q)

    if len(devices) > 1:
        mesh = jax.sharding.Mesh(np.array(devices), ("pop",))
        spec = jax.sharding.PartitionSpec
        local = jax.shard_map(local, mesh=mesh, in_specs=(spec("pop"),) + (spec(),) * len(args),
                           out_specs=spec("pop"), check_vma=False)
    out = local(params, *args)
    return jax.tree.map(lambda x: x[:size], out) if pad else out


@jax.jit
def predict_population(params: dict[str, DriverParams], prepared: PreparedExperiment,
                       active: dict | None = None) -> dict[str, Prediction]:
    """``predict_experiment`` for a population: each field of ``params`` has a leading
    population axis (see ``map_population``). Compiled once per shapes."""
    return map_population(predict_experiment, params, prepared, active)


@functools.partial(jax.jit, static_argnames=("free",))
def jacobian_population(params: dict[str, DriverParams], prepared: PreparedExperiment,
                        active: dict | None = None, *, free: tuple[str, ...] = PARAM_NAMES):
    """``prediction_jacobian`` for a population (see ``map_population``)."""
    return map_population(functools.partial(prediction_jacobian, free=free), params,
                          prepared, active)
