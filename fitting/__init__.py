"""fitting: fit jaxerode's material constants to target shapes with optimistix (a client of jaxerode)."""
