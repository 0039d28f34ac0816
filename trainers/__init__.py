"""Multi-agent trainers (MAPPO, MAPPO-PIS, MAA2C, MAACKTR) that consume any shieldpis shield.

This package imports torch; `shieldpis` itself never does.
"""
