"""The fast layer: code that exists only to be fast, kept out of the files a student reads.

Every piece here is a drop-in for a readable reference function elsewhere in the package, with
the same inputs and outputs, and ``tests/test_fast.py`` holds each one equal to its reference
(bit for bit where the arithmetic is the same, else to float32 rounding, with the reason). An
algorithm chooses between the reference and the fast piece with one switch, its config's
``fast`` field; the notebooks show the readable reference.

Why it is needed at all: the report's networks have 10 hidden units, so on a CPU the cost of a
training step is torch's fixed overhead per call (tens of microseconds), not arithmetic. Numpy
passes over the same weights, written-out gradients and batched small matrix products remove
most of those calls.

* :mod:`pppo_lite.fast.nets`: numpy forward and backward passes of sigmoid/tanh MLPs, and a
  two-action sampler (drop-ins for ``net(obs)``, autograd, and :func:`core.sample_categorical`).
* :mod:`pppo_lite.fast.ppo`: PPO's minibatch update with numpy gradients (a drop-in for
  :func:`pppo_lite.ppo.ppo_update`: the same minibatches, clip and optimizer).
* :mod:`pppo_lite.fast.pppo`: PPPO's PPO-clip steps, g_C, step KL and value fit by those
  passes, the KL projection's Fisher-vector products as a forward-mode and a backward pass, and
  GAE over whole episodes as one matrix product.
* :mod:`pppo_lite.fast.cpo`: for the report's two-action policy the whole CPO update in numpy
  (a drop-in for :func:`pppo_lite.cpo.cpo_update`); for other policies CPO's Fisher-vector
  products through the logits' Jacobian (for small networks the Fisher matrix formed once, and
  conjugate gradient in numpy); both critics fitted as one stacked network with a written-out
  Adam, and one GAE pass for reward and cost (drop-ins for :func:`pppo_lite.core.fisher_product`,
  :class:`pppo_lite.core.ValueCritics` and :func:`pppo_lite.core.reward_and_cost_gae`).
* :mod:`pppo_lite.fast.optim`: torch's Adam and SGD steps in numpy on the parameters and the
  optimizer's own state (a drop-in for setting ``p.grad`` and calling ``opt.step()``).
* :mod:`pppo_lite.fast.sdqn`: sDQN's per-state LP solved for a whole minibatch of states at once
  (a drop-in for :func:`pppo_lite.sdqn.solve_lp`), and its Q step for the three Q networks
  stacked in one vector (a drop-in for :func:`pppo_lite.sdqn.update_q`).
* :mod:`pppo_lite.fast.seeds`: the seeds of one configuration trained side by side, their
  episodes stepped as one vector env (CartPole's physics in fewer numpy calls) with one
  stacked policy forward (what
  :func:`pppo_lite.core.collect_episodes` gives each run alone, bit for bit), sDQN's Q steps as
  one stacked pass over every run's networks (:func:`pppo_lite.fast.sdqn.q_steps`, each run's
  step alone, bit for bit), CPO's critic fits as one (:func:`pppo_lite.fast.cpo.fit_together`);
  the process and Ray backends of :func:`pppo_lite.experiment.run_all` run such groups as one
  task.
"""
from pppo_lite.fast.nets import (numpy_backprop_supported, numpy_backward, numpy_forward,
                                 numpy_forward_cached, sample_categorical)

__all__ = ["numpy_forward", "numpy_forward_cached", "numpy_backward", "numpy_backprop_supported",
           "sample_categorical"]
