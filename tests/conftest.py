import os

# Tests run on the CPU with small configs; keep XLA from grabbing every core's worth of threads
# beyond what the machine has.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
