"""Pytree helpers: a frozen-dataclass pytree whose constructor validates (but whose unflatten
does not), and `tie_to`, which makes a loop's initial carry depend on its inputs.

JAX rebuilds pytrees with arbitrary leaves (tracers, axis specs such as 0 or None, sentinels), so
validation cannot live in an unflatten path.  `pytree_dataclass` registers a frozen dataclass whose
`__init__`/`__post_init__` runs only when a user constructs it (or calls `dataclasses.replace`),
while JAX's unflatten bypasses `__init__` entirely.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax
import numpy as np

T = TypeVar("T")


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make `cls` a frozen dataclass registered as a pytree; fields with metadata static=True
    are static (part of the tree structure), all others are leaves."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = tuple(f.name for f in fields if not f.metadata.get("static", False))
    meta = tuple(f.name for f in fields if f.metadata.get("static", False))

    def flatten_with_keys(obj):
        children = tuple((jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in data)
        return children, tuple(getattr(obj, n) for n in meta)

    def flatten(obj):
        return tuple(getattr(obj, n) for n in data), tuple(getattr(obj, n) for n in meta)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for n, v in zip(data, children):
            object.__setattr__(obj, n, v)
        for n, v in zip(meta, aux):
            object.__setattr__(obj, n, v)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls


def static_field(**kwargs: Any) -> Any:
    """A dataclass field that is part of the pytree structure (hashable, not traced)."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def is_concrete(x: Any) -> bool:
    """True when x holds actual numbers (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def concrete_array(x: Any) -> np.ndarray | None:
    """x as a float64 NumPy array, or None when x is traced (validation is then skipped)."""
    if not is_concrete(x):
        return None
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        return None


def tie_to(inputs: Any, tree: T) -> T:
    """`tree` with its values unchanged, but each numeric or boolean leaf (not a PRNG key)
    traced as a function of every float leaf of `inputs`, so that a derivative with respect to
    `inputs` is nonzero in every float leaf and, under a vmap over `inputs`, those leaves are
    batched.

    Why: `jax.jvp` (and `jax.grad` through it) of a scan or fori_loop whose initial carry has
    symbolically zero tangents in some leaves (an initial state does not depend on the gains)
    differentiates the loop body, finds those tangents nonzero after one step, and
    differentiates the body again; a vmap does the same with a carry that starts unbatched
    (one initial state for all draws).  With every tangent nonzero and every leaf batched from
    the start each happens once (a faster trace and a smaller program).  A select on a constant
    predicate does it: the values stay exact (even when an input is not finite) and XLA folds
    the select and the unused sum away.
    """
    import jax.numpy as jnp

    def is_float(x):
        return jnp.issubdtype(jnp.result_type(x), jnp.floating)

    leaves = [x for x in jax.tree_util.tree_leaves(inputs) if is_float(x)]
    if not leaves:
        return tree
    anchor = sum(jnp.sum(x) for x in leaves)
    # Integer and boolean leaves (a failure flag) are tied too, for the vmap: they have no
    # tangent, but one that starts unbatched makes the body be batched twice.
    def tied(a):
        dtype = jnp.result_type(a)
        # PRNG keys and float0 (the cotangent of an integer) have no value to tie to
        if not (jnp.issubdtype(dtype, jnp.number) or jnp.issubdtype(dtype, jnp.bool_)):
            return a
        return jnp.where(True, a, anchor.astype(dtype))

    return jax.tree_util.tree_map(tied, tree)
