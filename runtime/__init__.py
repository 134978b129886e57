"""What every process of the rig stands on, the launcher's and the standalone ones alike.

The scenario (its loader, gain design, driver profiles and fault schedules), the clock and
timing statistics, opening CAN buses and Zenoh sessions, the processes' shared arguments
and lifeline, per-tick trace and ``truth.csv`` writing. A firmware or plant process
imports from here and never from ``hil``, which keeps the rig itself (launcher,
supervision, recording, reports), so it runs without the rig against a real bus.
"""
