"""Helpers for tests that inspect traced programs."""

import collections

try:
    from jax.extend.core import jaxprs_in_params
except ImportError:  # jax before 0.5
    from jax.core import jaxprs_in_params


def primitive_counts(jaxpr) -> collections.Counter:
    """How often each primitive occurs in a jaxpr, sub-jaxprs (scan, jit, cond) included."""
    counts = collections.Counter()

    def walk(j):
        for e in j.eqns:
            counts[e.primitive.name] += 1
            for sub in jaxprs_in_params(e.params):
                walk(sub)

    walk(jaxpr.jaxpr)
    return counts
