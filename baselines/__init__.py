"""Full-Bayesian SLAM baselines on the common mapper contract (design section 3)."""
