"""Ground-truth labels from motion capture: labels, clock alignment, the PM baselines."""
