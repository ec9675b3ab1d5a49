"""Vehicle dynamics: the paper's dynamic bicycle model (``dbm``) and a richer terrain plant
(``plant``) that stands in for the real car in hardware-free tests."""
