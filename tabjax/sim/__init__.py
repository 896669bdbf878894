"""The simulation layer: integrators, the closed loop under ``lax.scan``, online metrics, the batch
runner, the paper's experiments and parameter validation."""
