"""One run, two placements (Sample Factory's runner_serial / runner_parallel).

Both runners take the run's roles from :func:`navistar.runners.roles.local_roles` and each role's slice of the
run config from :mod:`navistar.runners.roles`, ask the run's method builder (:mod:`navistar.builders`) for its
agent, learner worker, actor policies and replay settings, and build the same role loops
(:class:`actors.main.ActorLoop`, :class:`learner.main.LearnerLoop`, :class:`reward_model.server.RewardModelLoop`,
:class:`reward_model.sources.TeacherLoop` around a :class:`replay.store.ReplayStore`) with the same hooks
(:mod:`navistar.runners.hooks`: the resume check, validation with best.pt, the final test, the run's summary):

* :mod:`navistar.runners.serial`: every role in this process, over the in-process transport;
* :mod:`navistar.runners.cluster`: every role in its own process, over Zenoh, under a supervisor.

Both ``train`` functions have one signature and return the same summary keys.
"""
