"""What the tests and the benchmarks share: servers, samples, a load generator, browsers."""
