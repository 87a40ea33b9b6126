"""Simulation of the room, pure and seeded (explicit ``numpy.random.Generator``s throughout).

- ``trajectory``: tag paths (static, walk, figure-eight, scripted); ``blinks``: the paper's noise model
  for measurement records; ``bias``: hardware biases of real magnitudes.
- ``clock``: drifting crystals; ``channel``: flight time, phase, power, NLOS and multipath per receiver;
  ``receiver``: DW1000 quantisation into raw register values.
- ``messages``: the MAC as tags understand it; ``tag``: tag firmware (unscheduled or slotted blinks,
  joins, clock discipline); ``engine``: the event-driven room (collisions, half-duplex LoRa gateway,
  ground truth); ``controller``: a minimal reference MAC controller; ``scenario``: ready-made rooms.
"""
