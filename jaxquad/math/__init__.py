"""Mathematics: SO(3), 3-vectors in component form, pytree helpers, XLA fences."""
