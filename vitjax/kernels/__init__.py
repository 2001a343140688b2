"""The project's own C++ kernels for XLA:CPU (jax.ffi): sources, the builder, their JAX bindings."""
