"""3-vectors and 3x3 matrices in component form: pytrees of scalar leaves.

The vehicle's equations are written once, on `Vec3` and `Mat3`.  For one vehicle every leaf
is a scalar; under `jax.vmap`, or on a batch-last block of vehicles, every leaf is a (B,)
array, so that each value of a physics step is one contiguous row of the batch.

Convert at the edges with `Vec3.of` / `Mat3.of` (from (3, ...) and (3, 3, ...) arrays, the
component-first layout of `so3`) and `.array()`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array, lax

__all__ = ["Vec3", "Mat3", "split", "exp_coefficients", "exp_small", "exp_small_e3",
           "exp_with", "apply", "apply_T"]


def split(a: Array) -> list[Array]:
    """The entries of `a` along its first axis: (n, ...) -> n arrays of shape (...).

    One `lax.split` rather than n index slices: in reverse mode a slice transposes into a
    zero array of a's shape with one entry set, a split into one concatenate.
    """
    return [p.reshape(p.shape[1:]) for p in lax.split(a, (1,) * a.shape[0])]


class _Parts:
    """A pytree node of three named parts (`__slots__`), each a leaf or a node."""

    __slots__ = ()

    def __init__(self, a, b, c):
        for name, value in zip(self.__slots__, (a, b, c)):
            setattr(self, name, value)

    def tree_flatten(self):
        return tuple(getattr(self, name) for name in self.__slots__), None

    @classmethod
    def tree_unflatten(cls, _, leaves):
        return cls(*leaves)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(repr(getattr(self, n)) for n in self.__slots__)})"


@jax.tree_util.register_pytree_node_class
class Vec3(_Parts):
    """A 3-vector as three scalars (x, y, z), or three (B,) rows of a batch."""

    __slots__ = ("x", "y", "z")

    @classmethod
    def of(cls, a: Array) -> "Vec3":
        """From a (3, ...) array."""
        return cls(*split(jnp.asarray(a)))

    @classmethod
    def zeros_like(cls, s) -> "Vec3":
        """The zero vector, its components shaped like the scalar `s`."""
        z = jnp.zeros_like(s)
        return cls(z, z, z)

    def array(self) -> Array:
        """As a (3, ...) array."""
        return jnp.stack(jnp.broadcast_arrays(self.x, self.y, self.z))

    def __add__(self, o: "Vec3") -> "Vec3":
        return Vec3(self.x + o.x, self.y + o.y, self.z + o.z)

    def __sub__(self, o: "Vec3") -> "Vec3":
        return Vec3(self.x - o.x, self.y - o.y, self.z - o.z)

    def __neg__(self) -> "Vec3":
        return Vec3(-self.x, -self.y, -self.z)

    def __rmul__(self, s) -> "Vec3":  # scalar * vector
        return Vec3(s * self.x, s * self.y, s * self.z)

    def dot(self, o: "Vec3"):
        """The inner product, a scalar."""
        return self.x * o.x + self.y * o.y + self.z * o.z

    def cross(self, o: "Vec3") -> "Vec3":
        """The cross product self x o."""
        return Vec3(self.y * o.z - self.z * o.y, self.z * o.x - self.x * o.z,
                    self.x * o.y - self.y * o.x)

    def norm(self):
        """|self|, with a finite gradient at 0 (double where: sqrt is not differentiable at 0)."""
        sq = self.dot(self)
        pos = sq > 0
        return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


@jax.tree_util.register_pytree_node_class
class Mat3(_Parts):
    """A 3x3 matrix as three rows of `Vec3` (row-major, like the (3, 3) arrays elsewhere)."""

    __slots__ = ("r0", "r1", "r2")

    @classmethod
    def of(cls, A: Array) -> "Mat3":
        """From a (3, 3, ...) array."""
        return cls(*(Vec3(*split(row)) for row in split(jnp.asarray(A))))

    def array(self) -> Array:
        """As a (3, 3, ...) array."""
        return jnp.stack([self.r0.array(), self.r1.array(), self.r2.array()])

    def col(self, j: int) -> Vec3:
        """Column j (0, 1 or 2)."""
        pick = ("x", "y", "z")[j]
        return Vec3(getattr(self.r0, pick), getattr(self.r1, pick), getattr(self.r2, pick))

    def __matmul__(self, o):
        """Matrix times `Vec3`, or matrix times `Mat3`."""
        if isinstance(o, Vec3):
            return Vec3(self.r0.dot(o), self.r1.dot(o), self.r2.dot(o))
        c0, c1, c2 = o.col(0), o.col(1), o.col(2)
        return Mat3(*(Vec3(r.dot(c0), r.dot(c1), r.dot(c2)) for r in (self.r0, self.r1, self.r2)))


def apply(M: Mat3 | Vec3, v: Vec3) -> Vec3:
    """M v, for a full `Mat3` or a diagonal matrix given as the `Vec3` of its diagonal."""
    if isinstance(M, Vec3):
        return Vec3(M.x * v.x, M.y * v.y, M.z * v.z)
    return M @ v


def apply_T(M: Mat3 | Vec3, v: Vec3) -> Vec3:
    """M^T v, for a full `Mat3` or a diagonal one given as a `Vec3`."""
    if isinstance(M, Vec3):
        return apply(M, v)
    return v.x * M.r0 + v.y * M.r1 + v.z * M.r2


# --- the exponential map for small rotations ---------------------------------------------------

EXP_SMALL_MAX = 1.0  # rad: the range of `exp_small`


def _exp_series(x):
    """(A, B, dA/dx, dB/dx) of `exp_coefficients` by Horner's rule and its derivative.

    The series are cut where the first dropped term is below the dtype's rounding at t = 1
    (t^10/11! = 2.5e-8 in float32, t^18/19! = 8e-18 in float64)."""
    terms = 4 if jnp.result_type(x) == jnp.float32 else 8
    a = b = jnp.ones_like(x)
    da = db = jnp.zeros_like(x)
    for k in range(terms, 0, -1):  # A = sum (-x)^k/(2k+1)!, B = sum (-x)^k/(2k+2)!
        ca, cb = (2 * k) * (2 * k + 1), (2 * k + 1) * (2 * k + 2)
        da, db = -(a + x * da) / ca, -(b + x * db) / cb
        a, b = 1.0 - x * a / ca, 1.0 - x * b / cb
    return a, 0.5 * b, da, 0.5 * db


# The derivative is given rather than traced: JAX's own tangent of the Horner loop is a chain
# through every term, which XLA then copies into the loops of a gradient's transpose; the
# series' own derivative makes the tangent two products.
@jax.custom_jvp
def exp_coefficients(x):
    """Rodrigues' A = sin(t)/t and B = (1 - cos(t))/t^2 from x = t^2 (t = |w| <= 1 rad).

    Both are entire functions of t^2: their Taylor series give them to rounding with no
    square root, sine, cosine or division, and a finite gradient at t = 0.
    """
    return _exp_series(x)[:2]


@exp_coefficients.defjvp
def _exp_coefficients_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    a, b, da, db = _exp_series(x)
    return (a, b), (da * dx, db * dx)


def exp_with(w: Vec3, a, b) -> Mat3:
    """I + a hat(w) + b (w w^T - |w|^2 I): Rodrigues' formula given its coefficients."""
    x = w.dot(w)
    bx, by, bz = b * w.x, b * w.y, b * w.z
    return Mat3(Vec3(1.0 + bx * w.x - b * x, bx * w.y - a * w.z, bx * w.z + a * w.y),
                Vec3(bx * w.y + a * w.z, 1.0 + by * w.y - b * x, by * w.z - a * w.x),
                Vec3(bx * w.z - a * w.y, by * w.z + a * w.x, 1.0 + bz * w.z - b * x))


def exp_small(w: Vec3) -> Mat3:
    """exp(hat(w)) for a rotation vector with |w| <= `EXP_SMALL_MAX` (1 rad)."""
    return exp_with(w, *exp_coefficients(w.dot(w)))


def exp_small_e3(w: Vec3) -> Vec3:
    """exp(hat(w)) e3, the third column of `exp_small(w)`."""
    x = w.dot(w)
    a, b = exp_coefficients(x)
    bz = b * w.z
    return Vec3(bz * w.x + a * w.y, bz * w.y - a * w.x, 1.0 + bz * w.z - b * x)
