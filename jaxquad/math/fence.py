"""Fences: values that XLA:CPU must compute once, not copy into every loop that reads them.

XLA:CPU fuses a cheap value into every loop (fusion) that reads it and recomputes it there.
In the rollout's control step many values (the state, the guidance frame, the sliding
variables, the control output) feed dozens of loops over the batch, and in a gradient's
linearised and transposed programs dozens more.  A fenced value is computed once: in a plain
program the fence is a call XLA does not fuse through; where JAX differentiates, the value and
its tangent are divided by a run-time 1, a division being an operation XLA never duplicates
into several loops.  The values are unchanged.

The rollout makes the fence of each control step (`make_fence`) and hands it to the controllers
that take one (`controllers.Controller.takes_fence`); anywhere else `no_fence` stands in.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp

__all__ = ["Fence", "make_fence", "no_fence"]

Fence = Callable[[Any], Any]  # tree -> the same tree, the same values


def no_fence(tree: Any) -> Any:
    """The identity: the fence outside a rollout."""
    return tree


@jax.custom_jvp
def _fenced(a, one):
    return a


@_fenced.defjvp
def _fenced_jvp(primals, tangents):
    (a, one), (ta, _) = primals, tangents
    return a / one, ta / one


def _fence(tree: Any, one) -> Any:
    return jax.tree_util.tree_map(
        lambda a: _fenced(a, one) if jnp.issubdtype(jnp.result_type(a), jnp.floating) else a,
        tree)


def make_fence(one) -> Fence:
    """The fence of one control step.

    Args:
      one: a scalar equal to 1 that XLA cannot know to be 1 before run time (the rollout's
        `k < n_control` for the step index k), so that dividing by it is not folded away.

    Returns:
      tree -> the same tree: every float leaf fenced, other leaves (flags) passed through.
    """
    return functools.partial(_fence, one=one)
