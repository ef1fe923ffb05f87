"""Drivers that read the true state: the rule-based expert that demonstrates and labels."""
