"""The grasp-margin LP: setup, interior point, polish, smooth margin (JAX) and the native kernel."""
