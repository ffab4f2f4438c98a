"""Float64 NumPy reference implementations: clear, vectorised, the truth for tests."""
