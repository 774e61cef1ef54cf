"""crguard.drivers: bytes on wires ↔ typed samples and commands (SI units, monotonic seconds).

Modules (nothing is imported or built here; import what you use):

- `base`: `Endpoint` / `Driver` / `CommandOutput` abstract bases, counters, errors.
- `protocol_udp`, `protocol_can`: encode + decode of every message (UDP layouts in
  configs/protocols/udp_strings.md, CAN in configs/can/crguard.dbc).
- `udp_strings`, `can_motor`, `can_skin`: receive drivers; `commands`: UDP and CAN outputs.
- `registry`: name → class, merged with the `crguard.drivers` entry-point group.
- `sim/`: the simulated robot (robot, plant, scenario files, transport), a room of its own.
- `testing`: the `leak_check` pytest fixture and `wait_for`.
"""
