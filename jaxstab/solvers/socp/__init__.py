"""The contact margin: an interior point for second-order cones (exact friction cones) and for
the inscribed-pyramid LP, in JAX, batch-last."""
