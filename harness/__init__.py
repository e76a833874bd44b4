"""Test harnesses for the workstation: the seeded fuzzer and the UDP link fault proxy.

`fuzz` generates hostile inputs and classifies what a target does with each (mission loader, pymavlink's
parser, the SITL endpoint); `bridge_target` aims it at the bridge's link and bundle loader; `faultproxy`
sits between bridge and SITL and drops, delays, duplicates, reorders or blacks out datagrams. They serve
tests and benchmarks; a companion computer never runs them.
"""
