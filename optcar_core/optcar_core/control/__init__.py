"""Controllers: pure pursuit (a geometric baseline and data-collection driver) and, later, MPPI."""
