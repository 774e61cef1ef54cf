"""crguard.drivers.sim: the simulated robot, speaking the real robot's wire protocols.

- `robot`: `SimRobot` (physics, sensors, commands) and `main` for `crguard simrobot`;
- `plant`: the mechanisms it steps (linearized, momentum, the coupled two-segment chain);
- `scenario`: the scenario files (motions, contacts, sensor noise) it runs;
- `transport`: its emitters (UDP strings, CAN motors and skin) and command receivers;
- `emitter`: its sensor thread (packets from the newest physics state out, commands in);
- `compliance`: its pose hold after a quick stop and its compliance admittance;
- `build`: its contact layout and its plant stepper by name.
"""
