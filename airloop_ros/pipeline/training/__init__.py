"""Lifelong training beside the node: the trainer thread (``trainer``) or the learner in a process of
its own (``learner_process`` / ``learner_child``, weights back through ``weight_slots``).

``learner_setup`` builds the learner from the settings, ``learner_ops`` is what the node does to its
memory in both modes, ``state_file`` is the node's state file (where states may live, what one
holds), ``trainer_state`` saves and loads it through the trainer,
``train_cli`` is ``airloop-train STATE --steps N`` (idle consolidation offline) and ``allocator``
tunes the C allocator of a long-running training process.
"""
