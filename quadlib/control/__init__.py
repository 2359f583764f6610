"""Single-vehicle controllers (thesis chapter 4): the cascade PD (4.1)-(4.13) and the NMPC (4.44)-(4.62)."""
