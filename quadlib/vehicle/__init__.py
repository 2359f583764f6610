"""The vehicle (thesis chapter 3, section 4.5): parameters (Table 4.2), the model (3.30), references."""
