"""Tests of `stewart follow`: the datagrams, the streamed set-point, trajectory files and the command."""
