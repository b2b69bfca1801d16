"""hexapose.daemon: the imperative shell (bus, clock, sockets, threads) around the pure solvers."""
