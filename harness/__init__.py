"""Test harnesses for the workstation: the seeded fuzzer and the UDP link fault proxy.

`fuzz` runs a target on hostile inputs and classifies what it does with each; `fuzz_frames` and
`fuzz_documents` generate them (MAVLink bytes and frames; mission YAML and policy bundles), `fuzz_targets`
holds the targets (mission loader, pymavlink's parser, the SITL endpoint) and `bridge_target` aims it at the
bridge's link and bundle loader; `faultproxy` sits between bridge and SITL and drops, delays, duplicates,
reorders or blacks out datagrams. They serve tests and benchmarks; a companion computer never runs them.
"""
