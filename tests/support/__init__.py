"""Test support shared by the test folders and the benchmarks: real map packages and a real
service in this process (never shipped in a production package)."""
