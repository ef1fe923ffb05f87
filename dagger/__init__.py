"""edgebc.dagger — DAgger: drive the current policy, let the expert label what it visits, retrain, repeat.

Builds on every stage below it (simharness collects and judges, bc trains, export writes the bundle, the
runtime drives it); nothing in the product imports it. ``edge-dagger`` is its command.
"""
