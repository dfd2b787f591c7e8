"""Driving a real RWI B21r over its serial line (rFLEX), safely; and an emulator to test it.

* :mod:`.rflex`   - pure codec and framer (bytes in, packets out), B21r units
* :mod:`.link`    - transport: any pyserial URL, reader thread
* :mod:`.guards`  - the safety-abort guards: the only code that writes motion
* :mod:`.bridge`  - fitness cases with THE interpreter, run logs, the paper's reposition
* :mod:`.emulator`, :mod:`.faults` - a simulator-backed fake B21r with scriptable faults
* :mod:`.robot_fitness` - evolution on the robot with an append-only evaluation journal
* :mod:`.campaign` - the fault campaign

Nothing here is imported by ``import gprobot``; see ``docs/robot.md``.
"""
