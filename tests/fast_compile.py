"""Compile-time settings of the test processes (imported by conftest, and by the processes tests
start that run JAX programs the suite also compiles)."""

import os


def unroll_cpu_threefry() -> bool:
    """Lower the threefry PRNG on CPU as JAX does on other backends (its 5 rounds unrolled, an
    out-of-line function) instead of as a 5-step while loop: XLA:CPU compiles a while loop per
    random draw slowly (the tiny dCAP's initialisation 2.8 s instead of 8.1 s, the default one's
    4.0 s instead of 12.3 s; but ``gnss.simulate_gnss_imu`` 16 s instead of 7.5 s). The same uint32
    random bits; a float drawn from them can differ in the last place where XLA fuses the conversion
    with the bits (dCAP's initial parameters came out bit-equal; 122 of 250 wheel-speed samples of
    ``simulate_gnss_imu`` by 1 ulp). Uses JAX internals: where they moved, nothing changes.
    ``DCAP_TEST_ROLLED_THREEFRY=1`` keeps JAX's own lowering. Returns whether it applied."""
    if os.environ.get("DCAP_TEST_ROLLED_THREEFRY") == "1":
        return False
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as t2

        mlir.register_lowering(t2.threefry2x32_p, t2._threefry2x32_lowering_rule, platform="cpu", inline=False)
    except (ImportError, AttributeError):
        return False
    return True


def roll_cpu_threefry() -> None:
    """Back to JAX's own lowering (the while loop), for programs that compile faster with it."""
    from jax._src.interpreters import mlir
    from jax._src.random import threefry2x32 as t2

    mlir.register_lowering(t2.threefry2x32_p, t2._threefry2x32_cpu_lowering_rule, platform="cpu")
