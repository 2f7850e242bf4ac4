"""Pure computation, no I/O: geometry, the class model, the gtsam wrapper and the method with its baselines (optimize/)."""
