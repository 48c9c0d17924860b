"""One graph, two executors: the node interface and the executors that run nodes.

- :mod:`shared.pipeline.node`: what a node is (typed inputs and outputs, a timer, explicit time).
- :mod:`shared.pipeline.core`: what running a node means in both executors (the one handler-error
  policy, the input checks, publishing through a transport, the timer grid, health).
- :mod:`shared.pipeline.sim_executor`: every node in one process on simulated time
  (deterministic; the tests and `vbt run`).
- :mod:`shared.pipeline.zenoh_executor`: one node per process over Zenoh on the wall clock
  (`vbt service`, `vbt up`, docker compose).
"""
