"""One run, two placements (Sample Factory's runner_serial / runner_parallel).

Both runners build the same role loops from the run config, :class:`actors.main.ActorLoop`,
:class:`learner.main.LearnerLoop`, :class:`reward_model.server.RewardModelLoop` and
:class:`reward_model.sources.TeacherLoop` around a :class:`replay.store.ReplayStore`, and the
same hooks (:mod:`navistar.runners.hooks`: validation with best.pt, the final test):

* :mod:`navistar.runners.serial`: every role in this process, over the in-process transport;
* :mod:`navistar.cluster`: every role in its own process, over Zenoh, under a supervisor.
"""
