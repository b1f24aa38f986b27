"""Small model sizes shared by the tests: a Di-SkilL iteration of 3 experts x 8 episodes in milliseconds."""

TINY = dict(
    num_experts=3,
    samples_per_expert=8,
    context_batch_size=64,
    num_reference_contexts=64,
    expert_hidden_sizes=[16],
    critic_hidden_sizes=[8],
    context_hidden_sizes=[8],
    expert_epochs=5,
    critic_epochs=5,
    context_epochs=5,
)

#: BBRL (one expert) at the same scale: 20 episodes per iteration
TINY_BBRL = dict(samples_per_iteration=20, expert_hidden_sizes=[16], critic_hidden_sizes=[8], expert_epochs=5)
