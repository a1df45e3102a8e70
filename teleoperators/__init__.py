"""Live pilots: a folder per input source (config and driver), on one framework (`teleoperators.live`).

A live source is a reader that only hands the latest device sample over (a thread, task or child process)
plus a pure mapping from the sample to a Cartesian target and an enable state. The station's step code
stays pure: the shell hands each tick's sample to the operator before the step, records it, and an offline
replay hands the recorded samples through the same mapping (DESIGN.md §4).
"""
