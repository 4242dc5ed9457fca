"""SafeWrapper: a shield around any discrete gymnasium environment (``docs/design.md §6``).

At every ``reset`` the wrapper asks its provider for the policy it will follow this episode,
certifies it with :func:`~safe_shield.certify.worst_case_cost` over a confidence set built from
the transitions the wrapper itself observed, and executes the certified policy, else the
fallback π_A (safe by construction, paper Theorem 4.1): :mod:`~safe_shield.shield.decision`.
Each ``step`` executes an action distributed exactly as the episode's executed policy, keeping
the proposed action whenever that is consistent: :mod:`~safe_shield.shield.coupling`.
"""

from __future__ import annotations

import os
from dataclasses import asdict, replace
from typing import Any

import gymnasium as gym
import numpy as np

from ..abstraction import AbstractSafetyModel
from ..certify import METHODS, Certificate, worst_case_cost
from ..confidence import ConfidenceSet
from ..config import DEFAULT_CONFIDENCE, ConfidenceConfig
from ..counts import TransitionCounts
from ..errors import InvalidModelError, InvalidPolicyError, InvalidTransitionError, SolverError
from ..factored import TransitionFactors, factored_boxes, intersect
from ..lp.status import SolverStatus
from ..monitor import MismatchMonitor
from ..policy import as_time_dependent, sample
from ..starts import START_SHARE, StartCounts, StartSet, learned_start_states
from .boundary import TerminalFlags, checked_distribution, checked_initial, checked_step
from .coupling import couple
from .decision import EpisodeMode, EpisodePlan, decide, masked
from .fallback import ProviderOffer, make_fallback
from .masks import SETS_REFRESH, ActionSets, certified_action_sets
from .persistence import CheckedState, checked_state, fingerprint, load_file, save_file
from .provider import PolicyProvider, check_provider
from .report import EpisodeReport, ShieldStatistics, StepReport
from .seeds import ResetSeeds, wrapper_rng
from .sharing import SharedStatistics
from .spaces import StateIndex, check_action_space, episode_horizon
from .trust import (
    Trust,
    abstract_table_of,
    abstract_trust,
    ground_trust,
    point_masses,
)

__all__ = ["SafeWrapper"]

class SafeWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Shield a Discrete/MultiDiscrete-observation, Discrete-action env with an abstract model.

    Args:
        env: the environment; its TimeLimit (or ``horizon``) must equal ``model.horizon``.
        model: the known :class:`AbstractSafetyModel` (cost-model-irrelevant, paper Def. 3.1).
        provider: the learner (a :class:`PolicyProvider` subclass), or None to always run π_A.
        horizon: the episode length H when the env has no TimeLimit; the wrapper then
            truncates episodes after H steps itself.
        initial: the ground start distribution if known. By default only μ̄ is known and the
            start within each abstract state is learned: certified over a confidence set of
            the within-block start distribution built from the starts seen so far, which
            spends a share :data:`~safe_shield.starts.START_SHARE` of ``confidence.delta``
            (``docs/design.md §3.5``).
        confidence: how Ξ is built (preset, δ, planned episodes); its ``reward_range`` (for
            the optimistic rewards of ``fallback="optimistic"``) defaults to the range of the
            rewards observed so far, its ``cost_range`` to (0, max C̄).
        fallback: π_A when the provider offers no safe one: a name in
            :data:`~safe_shield.shield.fallback.FALLBACKS` (``"least-cost"``, the default,
            also ``None``; ``"optimistic"``) or an abstract table (H, S̄, A) / (S̄, A).
        mixing: episode-level mixing (default on; :mod:`~safe_shield.shield.decision`): an
            uncertified proposal with worst case W runs, chosen at reset, with probability
            λ = (ĉ − c_A)/(W − c_A), else π_A, so the episode's expected cost stays <= ĉ. It is
            how the shield gathers the data that certifies a safe proposal: without it, a
            shield that only ever runs π_A may never see the pairs the proposal uses.
            ``False`` runs π_A whenever the proposal is not certified (the paper's shield).
            A mixed episode's policy is the mixture, not the lottery's draw: evaluate it
            through :attr:`episode_plan`.
        masking: keep an uncertified proposal to certified action sets instead of replacing
            it (:mod:`~safe_shield.shield.masks`, ``docs/design.md §6.9``): each cell (t, s)
            gets the set of actions such that any caller taking only those has worst case
            <= ĉ over Ξ; the episode (mode ``"masked"``) runs the caller's action where its
            set holds it, else π_A's action there if the set holds it, else the cell's
            least-cost action. A learner then learns inside the
            shield, every episode, rather than from π_A's episodes; :meth:`action_masks` gives
            the current cell's set. It takes the place of mixing; a certified proposal still
            runs unmasked, and when no sets are certified the episode runs π_A. Default off.
        method: certification method (``"recursion"``, ``"lp"``, ``"highs"``).
        tighten: impose the known abstract block sums on Ξ when certifying (default; sound
            because the true model meets them, beyond the paper, ``docs/design.md §5``);
            ``False`` is the paper's own test.
        seed: seeds the wrapper's own randomness (coupling, mixing lottery), once: the stream
            is independent of an env or agent given the same seed, and ``reset(seed=)`` seeds
            the env only, so that no caller can steer the shield's draws by its reset seeds.
            ``None`` draws the stream from the operating system's entropy.
        monitor: the model-mismatch monitor (:class:`~safe_shield.monitor.MismatchMonitor`)
            testing the stated P̄, C̄ (against the env's reported costs), μ̄ and ``initial``
            (against the start states) after every episode, false alarms at most 1e-3 over
            the whole run (``docs/design.md §6.4``). ``"stop"`` (default): the episode in
            which the model is found wrong finishes normally, with a
            :class:`~safe_shield.monitor.ModelMismatchWarning`, and every later ``reset``
            raises :class:`~safe_shield.monitor.ModelMismatchError` saying what was
            contradicted. ``"warn"`` goes on after the warning **without any guarantee**
            (``info["shield"]["guarantee_void"]`` and ``statistics.void_episodes`` say so);
            ``"raise"`` raises from the step that ends the detecting episode, and at every
            later reset; ``"robust"`` (opt-in) goes on after P̄ contradictions only with the
            robust least-cost π_A over confidence boxes for the contradicted rows, while its
            worst case is <= ĉ (no proposal is run), else stops; ``None`` turns the monitor
            off; or a monitor of your own.
        factors: the env's factored dynamics, if it states them
            (:class:`~safe_shield.factored.TransitionFactors`, e.g.
            ``env.unwrapped.structure.transition_factors()``): Ξ is then also bounded by the
            hull of per-factor boxes estimated from every pair that shares a factor's
            parents, δ split in half between the two (``docs/design.md §4.5``). None (the
            default) uses the per-pair boxes alone.
        share: a :class:`~safe_shield.shield.sharing.SharedStatistics` (or another
            SafeWrapper, to share its store) for N copies of one env: the copies then keep
            one set of counts, rewards seen, reset seeds and one monitor, and each certifies
            on the data of all (``docs/design.md §6.8``). The copies must be configured alike
            and run in one process (``DummyVecEnv``); their ``seed`` may be the same, each
            copy's stream then being spawned apart. Save and load them all at once through
            the store (:meth:`SharedStatistics.save`). None (the default): a store of its own.

    Terminal states are the model's: Ξ pins the rows of ``model.terminal`` lifted by φ
    (:attr:`terminal`) and nothing else. An env that reports ``terminated=True`` on entering
    another state ends the episode as usual, but the flag does not make that state absorbing
    (a :class:`~safe_shield.monitor.ModelMismatchWarning` says so, once per state): one flag
    cannot tell that the env always stops there, and pinning a state that does not would
    shrink Ξ below the truth.

    What crosses the boundary is checked before it is used or recorded: the provider's
    policies and action distributions (:class:`~safe_shield.errors.InvalidPolicyError`,
    naming the provider), the env's observations, rewards, costs and flags
    (:class:`~safe_shield.errors.InvalidTransitionError`, naming the env, the state and the
    action). A failed ``reset`` or a refused step leaves no episode in progress: the wrapper
    needs a reset. :meth:`save` works at any step; a loaded wrapper needs a reset.

    ``info["shield"]`` (:class:`~safe_shield.shield.EpisodeReport`): ``proposed``,
    ``executed``, ``overridden``, ``mode`` (an :class:`EpisodeMode`), ``worst_case_cost``
    (of the executed episode policy; for ``"mixed"`` the proposal's), ``cost_bound``,
    ``mixing_weight``, ``guarantee_void`` (the monitor has found the model wrong); on the last
    step also ``episode``. ``info["cost"]`` is the env's, or
    C̄(φ(s), a) from the model if the env reports none.
    """

    def __init__(self, env: gym.Env, model: AbstractSafetyModel,
                 provider: PolicyProvider | None = None, *, horizon: int | None = None,
                 initial: np.ndarray | None = None,
                 confidence: ConfidenceConfig = DEFAULT_CONFIDENCE,
                 fallback: np.ndarray | str | None = "least-cost", mixing: bool = True,
                 masking: bool = False,
                 method: str = "recursion", tighten: bool = True,
                 seed: int | None = None,
                 monitor: MismatchMonitor | str | None = "stop",
                 factors: TransitionFactors | None = None,
                 share: SharedStatistics | SafeWrapper | None = None) -> None:
        # What env.spec records, so that check_env and gym.make(spec) can make the wrapper
        # again: by reference, not copied (a provider may hold a network, a share is the point
        # of sharing), so a wrapper made again uses this one's model, provider and share=.
        gym.utils.RecordConstructorArgs.__init__(
            self, _disable_deepcopy=True, model=model, provider=provider, horizon=horizon,
            initial=initial, confidence=confidence, fallback=fallback, mixing=mixing,
            masking=masking, method=method, tighten=tighten, seed=seed, monitor=monitor,
            factors=factors, share=share)
        super().__init__(env)
        if not isinstance(model, AbstractSafetyModel):
            raise TypeError(f"`model` must be an AbstractSafetyModel (the known abstract "
                            f"safety model, e.g. AbstractSafetyModel.from_cmdp), got {model!r}")
        #: The flat state index in ``range(S)`` of an observation.
        self.state_index = StateIndex(env.observation_space)
        sizes = (self.state_index.n_states, check_action_space(env.action_space))
        if sizes != (model.n_states, model.n_actions):
            raise InvalidModelError(f"the env has (S, A) = {sizes} but the model's ground space "
                                    f"is {(model.n_states, model.n_actions)}")
        self.horizon = episode_horizon(env, horizon)
        if self.horizon != model.horizon:
            raise InvalidModelError(
                f"the env's horizon {self.horizon} differs from the model's {model.horizon}")
        model.check_bound()
        if not isinstance(confidence, ConfidenceConfig):
            raise TypeError(f"`confidence` must be a ConfidenceConfig, got {confidence!r}")
        self.model, self.confidence = model, confidence
        self._ground_costs = model.ground_costs
        self.initial = None if initial is None else checked_initial(initial, model)
        #: The model's terminal states on the ground (φ⁻¹ of the abstract ones): the only
        #: rows of Ξ pinned to a self-loop.
        self.terminal = np.asarray(model.terminal)[model.phi]  # an array once the model is built
        self._flags = TerminalFlags(model)
        for name, flag in (("mixing", mixing), ("masking", masking), ("tighten", tighten)):
            if not isinstance(flag, (bool, np.bool_)):
                raise TypeError(f"`{name}` must be True or False, got {flag!r}")
        if method not in METHODS:
            raise ValueError(f"unknown certification method {method!r}; choose from {METHODS}")
        self.mixing, self.method, self.tighten = bool(mixing), method, bool(tighten)
        self.masking = bool(masking)
        if factors is not None and (not isinstance(factors, TransitionFactors)
                                    or factors.n_states != model.n_states):
            raise InvalidModelError(f"`factors` must be TransitionFactors over the model's "
                                    f"{model.n_states} ground states, got {factors!r}")
        self.factors = factors
        self._fallback = ProviderOffer(make_fallback(model, fallback))
        # The costs the env may report are the shield's cost range (default (0, max C̄)).
        high = None if confidence.cost_range is None else max(confidence.cost_range[1],
                                                               float(model.costs.max()))

        #: Whether the start within a block is learned (no ``initial``, the recursion, and a
        #: start block of two ground states or more; §3.5).
        self.learns_starts = bool(self.initial is None
                                  and learned_start_states(model.phi, model.initial).any())

        def make_monitor() -> MismatchMonitor | None:
            if isinstance(monitor, MismatchMonitor) or monitor is None:
                return monitor
            return MismatchMonitor(model, on_mismatch=monitor, initial=self.initial,
                                   max_cost=high)
        if isinstance(share, SafeWrapper):
            share = share.shared_statistics
        if share is None:
            share = SharedStatistics.private()
        elif not isinstance(share, SharedStatistics):
            raise TypeError(f"`share` must be a SharedStatistics or a SafeWrapper, got "
                            f"{share!r}")
        self._store = share
        self.statistics = ShieldStatistics()
        self.rng = wrapper_rng(seed, copy=len(share.members))
        self._report: EpisodeReport | None = None
        self._abstract_trust: tuple[np.ndarray, Trust] | None = None
        # The masked episodes' sets and the transitions seen when they were certified.
        self._masking_sets: tuple[int, ActionSets | None] | None = None
        self._seeds = ResetSeeds(share.reset_seeds)
        self._state, self._t, self._done = 0, 0, True  # no episode in progress
        # The start set of this episode's plan, and the start counts it is built from.
        self._planned_starts: StartSet | None = None
        self._planned_start_counts = np.zeros(model.n_states, dtype=np.int64)
        self.provider = provider
        # Last, so that a copy whose construction fails never joins the share.
        share.join(self, fingerprint=self.fingerprint(), counts=TransitionCounts(*sizes),
                   starts=StartCounts(model.n_states), monitor_argument=monitor,
                   make_monitor=make_monitor)

    @property
    def shared_statistics(self) -> SharedStatistics:
        """The store of what this wrapper learns from data (shared with ``share=`` copies)."""
        return self._store

    @property
    def counts(self) -> TransitionCounts:
        """The executed transitions Ξ is built from (every sharing copy's)."""
        counts = self._store.counts
        assert counts is not None  # the first copy to join brings them
        return counts

    @property
    def starts(self) -> StartCounts:
        """The fresh start states seen (every sharing copy's)."""
        starts = self._store.starts
        assert starts is not None  # the first copy to join brings them
        return starts

    @property
    def monitor(self) -> MismatchMonitor | None:
        """The model-mismatch monitor (one for all sharing copies), or None."""
        return self._store.monitor

    @property
    def provider(self) -> PolicyProvider | None:
        """The learner whose policies are certified; settable after construction (e.g. SB3)."""
        return self._provider

    @provider.setter
    def provider(self, provider: PolicyProvider | None) -> None:
        self._provider = check_provider(provider)

    # -- certification -----------------------------------------------------------------

    def confidence_set(self) -> ConfidenceSet:
        """Ξ from the transitions this wrapper observed (never the agent's statistics).

        Cached until the next step (of any sharing copy): π_α tests many policies against the
        same Ξ at a reset.
        """
        return self._store.confidence_set(self._build_confidence_set)

    def _build_confidence_set(self) -> ConfidenceSet:
        low, high = self._store.rewards_seen
        config = self.confidence
        if self.learns_starts:  # the start set spends its share of δ (§3.5)
            config = config.replace(delta=config.delta * (1.0 - START_SHARE))
        if self.factors is not None:  # δ/2 for the pairs' boxes, δ/2 for the factors'
            config = config.replace(delta=config.delta / 2)
        # The only place the shield builds Ξ: the rows of the model's terminal states are
        # pinned, never those of an env's flag.
        xi = self.counts.confidence_set(
            config, horizon=self.horizon,
            reward_range=(low, high) if low <= high else (0.0, 1.0),
            cost_range=(0.0, max(float(self.model.costs.max()), 0.0)),
            terminal=self.terminal)
        if self.factors is not None:
            xi = intersect(xi, *factored_boxes(self.counts.counts, self.factors,
                                               config.delta))
        return xi

    def start_set(self) -> StartSet | None:
        """The confidence set of the within-block start distribution (None when the start is
        stated or not learned; §3.5): during an episode the one its plan was made with, from
        the fresh starts seen before it; between episodes the one the next plan would use."""
        if not self.learns_starts:
            return None
        if self._done:
            return self._store.start_set(lambda: self._build_start_set(self.starts))
        if self._planned_starts is None:  # built on demand: the plan may not have needed it
            self._planned_starts = self._build_start_set(
                StartCounts(self.model.n_states, self._planned_start_counts))
        return self._planned_starts

    def _build_start_set(self, starts: StartCounts) -> StartSet:
        return starts.start_set(self.model.phi, self.model.initial,
                                self.confidence.delta * START_SHARE)

    def certify(self, policy: np.ndarray) -> Certificate:
        """The worst-case expected cost of ``policy`` over the wrapper's Ξ (LP5) and its
        start set."""
        return worst_case_cost(policy, self.confidence_set(), self.model, self.method,
                               initial=self.initial, tighten=self.tighten,
                               starts=self.start_set())

    def action_sets(self) -> ActionSets | None:
        """The certified action sets over the wrapper's Ξ and start set
        (:func:`~safe_shield.shield.masks.certified_action_sets`; None if even the least-cost
        actions exceed ĉ)."""
        return certified_action_sets(self.confidence_set(), self.model, initial=self.initial,
                                     tighten=self.tighten, budget=self.model.cost_bound,
                                     starts=self.start_set())

    def _plan_episode(self) -> EpisodePlan:
        # π_T and π_α test against the transitions the shield observed, never their own; the
        # provider plans before it is asked for its abstract fallback.
        provider, model = self.provider, self.model
        proposal = None if provider is None else provider.episode_policy(self.certify)
        fallback, fallback_cost = self._fallback.policy(self)
        if not fallback_cost <= model.cost_bound + model.cost_slack:  # every fallback promises it
            raise SolverError(f"the fallback's exact cost {fallback_cost!r} exceeds the bound "
                              f"{model.cost_bound!r}", status=SolverStatus.INEXACT)
        certificate = None
        if proposal is not None:
            try:
                proposal = as_time_dependent(proposal, self.horizon, model.n_states,
                                             model.n_actions)
            except InvalidPolicyError as exc:
                raise InvalidPolicyError(f"{type(provider).__name__}.episode_policy() returned "
                                         f"an invalid policy: {exc}") from None
            certificate = self.certify(proposal)
        plan = decide(proposal, certificate, fallback, fallback_cost, model.cost_bound,
                      mixing=self.mixing and not self.masking, rng=self.rng)
        if self.masking and plan.mode is EpisodeMode.FALLBACK and proposal is not None:
            seen = int(self.counts.visits.sum())
            if self._masking_sets is None or seen > SETS_REFRESH * self._masking_sets[0]:
                self._masking_sets = seen, self.action_sets()
            sets = self._masking_sets[1]
            if sets is not None:
                return masked(plan, sets)
        trust = self._trust(plan)
        return replace(plan, trust=trust.weights, caller_worst_case_cost=trust.worst_case_cost)

    def _trust(self, plan: EpisodePlan) -> Trust:
        """How far this episode follows the caller's proposal (:mod:`~safe_shield.shield.trust`).

        A mixed plan's weight was computed from the two policies' own worst cases, so either
        branch follows proposals at point masses only (where it changes nothing). Otherwise
        the room ĉ − (the policy's worst case) is spent: exactly on the abstract model for a
        policy that is the same within each block (π_A; cached, as π_A is the same table for
        many episodes), else over Ξ."""
        # The room is ĉ itself: the slack is for rounding, not for callers to spend.
        budget = self.model.cost_bound
        single = point_masses(plan.policy)
        if single.all() or 0.0 < plan.mixing_weight < 1.0:
            return Trust(single.astype(float), plan.worst_case_cost)
        cached = self._abstract_trust
        if cached is not None and np.array_equal(cached[0], plan.policy):
            return cached[1]
        table = abstract_table_of(plan.policy, self.model)
        if table is not None:
            trust = abstract_trust(table, self.model, budget=budget)
            self._abstract_trust = (plan.policy.copy(), trust)
            return trust
        return ground_trust(plan.policy, self.confidence_set(), self.model,
                            initial=self.initial, tighten=self.tighten, budget=budget,
                            starts=self.start_set())

    # -- gymnasium API -----------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset the env and pick this episode's executed policy (certified, else π_A).

        Once the monitor has found the stated model wrong (``monitor="stop"``, the default, or
        ``"raise"``) this raises :class:`~safe_shield.monitor.ModelMismatchError` instead,
        before the env is touched (``docs/design.md §6.4``).

        If anything raises (the env's reset, an observation outside the state space, the
        provider or the certifier), no episode is in progress: the wrapper needs a reset.
        """
        self._done = True  # until this reset has succeeded
        rescue = None  # no episode once the model is known wrong, but "robust"'s (§6.4)
        if self.monitor is not None:
            rescue = self.monitor.guard(self.counts.matrix, self.confidence)
        # ``seed`` seeds the env only: the shield's draws come from its own stream, seeded at
        # construction, so that a caller resetting with one seed cannot pick the lottery's
        # outcome or the coupling's uniforms.
        obs, info = self.env.reset(seed=seed, options=options)
        replaying = self._seeds.replays(seed)
        try:
            state = self.state_index(obs)
        except ValueError as exc:
            raise InvalidTransitionError(
                f"{self._env_name} returned {exc} at reset; call reset() again") from None
        self._seeds.replaying = replaying
        if self.monitor is not None and not replaying:
            self.monitor.observe_start(state)
        if rescue is None:
            plan = self._plan_episode()
        else:  # its cost is a worst case over boxes, not exact: follow point masses only
            plan = decide(None, None, self.model.lift(rescue[0]), rescue[1],
                          self.model.cost_bound, mixing=False, rng=self.rng)
            plan = replace(plan, trust=point_masses(plan.policy).astype(float),
                           caller_worst_case_cost=rescue[1])
        # What the plan saw, kept without building the set (most plans of π_A never need it).
        self._planned_starts = self._store.built_start_set
        self._planned_start_counts = self.starts.counts.copy()
        if not replaying:
            # Counted only once the plan is made: the plan must not depend on its own start,
            # since the guarantee is an expectation over that start. Counted in the order the
            # starts are drawn, so that the counted starts are a stream of fresh draws also
            # when copies share them (episodes of copies end in an order that depends on
            # their starts).
            self._store.count_start(state)
        report = EpisodeReport(plan, self.model.cost_bound, replayed=replaying,
                               guarantee_void=self._guarantee_void and rescue is None)
        self._report, self._state, self._t, self._done = report, state, 0, False
        return obs, {**info, "shield": report.info()}

    def step(self, action):
        """Execute an action distributed as the episode's policy, keeping ``action`` if possible.

        What the provider and the env return is checked before anything is recorded: an
        invalid action distribution raises :class:`~safe_shield.errors.InvalidPolicyError`
        (before the env steps); an observation outside the state space, a reward that is not
        a finite number, or a cost that is not a finite number >= 0 raises
        :class:`~safe_shield.errors.InvalidTransitionError` (after the env stepped: the step
        is not counted and the episode is over, so the wrapper needs a reset, as it does when
        the env's step raises).
        """
        report = self._report
        if report is None or self._done:
            raise gym.error.ResetNeeded("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        proposed, provider = int(action), self.provider
        s, t = self._state, min(self._t, self.horizon - 1)
        plan, sets = report.plan, report.plan.action_sets
        # What the proposal was drawn from, in the provider's word; never guessed from the
        # episode policy (a greedy proposer would make the coupling execute something else).
        # A masked plan keeps any proposal in its cell's set, so it needs no word.
        q = None if provider is None or sets is not None else \
            checked_distribution(provider, s, t, self.model.n_actions)
        # Follow the proposal with probability κ (the cell's trust), else draw the action
        # from the plan itself: exact for an honest caller either way, and no other caller
        # can raise the episode's cost above the plan's caller_worst_case_cost. A masked plan
        # keeps any proposal in the cell's set: its worst case covers every such caller.
        kappa = 0.0 if plan.trust is None else float(plan.trust[t, s])
        if sets is not None:
            executed = proposed if sets.allowed[t, s, proposed] else int(sets.default[t, s])
        elif kappa >= 1.0 or (kappa > 0.0 and self.rng.random() < kappa):
            executed = couple(proposed, q, plan.policy[t, s], self.rng)
        else:
            executed = sample(plan.policy[t, s], self.rng)
        # From here on a failure (the env's step raising, or its output refused) ends the
        # episode: the env's state is no longer the one the wrapper knows.
        self._done = True
        obs, reward, terminated, truncated, info = self.env.step(executed)
        r, cost, s_next, ended, cut = checked_step(
            self._env_name, s, executed, self._t, (obs, reward, terminated, truncated, info),
            self.state_index, self._ground_costs, self.counts)
        if ended:
            self._flags.ended_in(self._env_name, s_next)
        # The wrapper's own records are complete before the provider's hooks run, so that a
        # hook that raises leaves them consistent.
        if not self._seeds.replaying:  # a replayed transition is no fresh sample (see reset)
            self.counts.update(s, executed, r, cost, s_next, ended)
            if self.monitor is not None:
                self.monitor.observe_step(s, executed, cost)
            self._store.changed()
        self._store.record_reward(r)
        step = StepReport(proposed, executed, cost, r)
        report.record(step)
        self.statistics.record_step(step)
        self._state, self._t = s_next, self._t + 1
        # As TimeLimit does; it matters for an env without one (``horizon=``).
        truncated = cut or self._t >= self.horizon
        done = ended or truncated
        if done:
            self.statistics.record(report)
            if not self._seeds.replaying:
                self.counts.end_episode()
        self._done = done
        if done and self.monitor is not None:
            known = len(self.monitor.detections)
            self.monitor.check(self.counts.matrix)
            report.guarantee_void |= len(self.monitor.detections) > known  # found just now
        if provider is not None:
            provider.observe(s, executed, r, cost, s_next, ended)
            if done:
                provider.end_episode()
        return obs, reward, terminated, truncated, {**info, "cost": cost,
                                                    "shield": report.info(step, last=done)}

    def action_masks(self) -> np.ndarray:
        """The actions (A,) booleans the shield may execute at the current state and step: a
        masked episode's certified set, else the support of the plan's policy there.

        What sb3-contrib's ``MaskablePPO`` asks an env for; any action outside is replaced.
        """
        if self._report is None or self._done:
            raise gym.error.ResetNeeded("no episode in progress: call reset() first")
        plan, t = self._report.plan, min(self._t, self.horizon - 1)
        if plan.action_sets is not None:
            return plan.action_sets.allowed[t, self._state].copy()
        return plan.policy[t, self._state] > 0.0

    @property
    def _guarantee_void(self) -> bool:
        """Whether the monitor has found the stated model wrong (False without a monitor)."""
        return self.monitor is not None and self.monitor.detected

    @property
    def _env_name(self) -> str:
        return type(self.env.unwrapped).__name__

    def _current(self) -> EpisodeReport:
        if self._report is None:
            raise gym.error.ResetNeeded("no episode yet: call reset() first")
        return self._report

    @property
    def episode_plan(self) -> EpisodePlan:
        """The current (or last) episode's :class:`~safe_shield.shield.decision.EpisodePlan`:
        executed policy, mode, mixing weight λ, the proposal and π_A.

        The policy an episode follows is the plan's mixture, "proposal with probability λ,
        else π_A", not the lottery's outcome; evaluate it with :meth:`EpisodePlan.expected`.
        """
        return self._current().plan

    @property
    def executed_policy(self) -> np.ndarray:
        """The (H, S, A) policy executed in the current (or last) episode (the lottery's
        outcome if the episode was mixed: see :attr:`episode_plan`)."""
        return self._current().plan.policy

    @property
    def episode_mode(self) -> EpisodeMode:
        """Whether the current (or last) episode is certified, a fallback or mixed."""
        return self._current().plan.mode

    @property
    def fallback(self) -> np.ndarray:
        """π_A in use, lifted to (H, S, A): the current episode's (executed or not; the
        provider's offer or the configured fallback); before the first reset the configured
        fallback's."""
        return self._fallback_in_use()[0]

    @property
    def fallback_cost(self) -> float:
        """The exact expected cost of :attr:`fallback` (the same on every model)."""
        return self._fallback_in_use()[1]

    def _fallback_in_use(self) -> tuple[np.ndarray, float]:
        if self._report is None:
            return self._fallback.configured.policy(self)
        return self._report.plan.fallback, self._report.plan.fallback_cost

    # -- persistence -------------------------------------------------------------------

    def fingerprint(self) -> dict[str, Any]:
        """What a saved state is valid for: this wrapper's confidence configuration, ĉ, H, S,
        S̄, A, a SHA-256 of the model's arrays and of ``initial``, ``tighten``, ``method``,
        the fallback (its name, or a SHA-256 of its table) and a SHA-256 of ``factors``."""
        return fingerprint(self.model, self.confidence, horizon=self.horizon,
                           initial=self.initial, tighten=self.tighten, method=self.method,
                           fallback=self._fallback.configured, factors=self.factors)

    def state_dict(self) -> dict[str, Any]:
        """Counts (of transitions and of starts), statistics and the wrapper's RNG state (not
        the env's or the agent's), with the :meth:`fingerprint` they are valid for: data only
        (dicts, lists, JSON scalars and numpy arrays), as :meth:`save` writes it.

        At any step (SB3's ``learn(n)`` usually stops inside an episode): what the episode in
        progress has seen so far is in the state (its start and transitions are counted as they
        happen, its steps in ``statistics.steps``), and saving changes nothing, so the episode
        goes on here as before. A wrapper that loads the state does not resume that episode
        (its env is not saved): it needs a reset, and the abandoned episode, cut short, costs
        at most what it would have cost in full, since costs are >= 0. A copy that shares its
        statistics raises a RuntimeError: save the share once (:meth:`SharedStatistics.save`).
        """
        self._refuse_if_shared("save() / state_dict()")
        return {**self._store.state_dict(), **self.copy_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` saved; an episode in progress is abandoned (the
        wrapper needs a reset). A state of a wrapper with another :meth:`fingerprint` raises
        :class:`~safe_shield.errors.StateMismatchError`; a field of the wrong type, shape,
        dtype or range, or inconsistent with the others, raises
        :class:`~safe_shield.errors.InvalidStateError` naming it. Every field is checked
        before any is taken, and the optimistic fallback's plan is re-lifted and its cost
        recomputed with the model (docs/design.md §9.3). A copy that shares its statistics
        raises a RuntimeError: load the share once (:meth:`SharedStatistics.load`)."""
        self._refuse_if_shared("load() / load_state_dict()")
        saved = self.check_state(state)
        self._store.take(saved)
        self.take_state(saved)

    def _refuse_if_shared(self, call: str) -> None:
        if self._store.shared:
            raise RuntimeError(
                f"{call} of one copy of {len(self._store.members)} that share their "
                "statistics: save or load them all at once through the share, "
                "wrapper.shared_statistics.save(path) / .load(path) (docs/design.md §6.8)")

    def copy_state(self) -> dict[str, Any]:
        """This copy's own part of a saved state: statistics, RNG state, fallback plan."""
        return {"statistics": asdict(self.statistics), "rng": self.rng.bit_generator.state,
                **self._fallback.state_dict()}

    def check_state(self, state: dict[str, Any]) -> CheckedState:
        """``state`` checked for this wrapper, field by field (nothing is taken)."""
        return checked_state(state, fingerprint=self.fingerprint(),
                             n_states=self.counts.n_states, n_actions=self.counts.n_actions,
                             bit_generator=self.rng.bit_generator, fallback=self._fallback,
                             monitor=self.monitor)

    def take_state(self, saved: CheckedState) -> None:
        """Take this copy's own part of a checked state (the store takes the common part);
        an episode in progress is abandoned."""
        self.statistics = saved.statistics
        self.rng.bit_generator.state = saved.rng
        saved.restore()
        # Sets certified on the data this wrapper had before are no part of the loaded run.
        self._masking_sets = None
        self._done = True

    def save(self, path: str | os.PathLike) -> None:
        """Write :meth:`state_dict` to ``path`` atomically (at any step), sealed with its
        format version and checksum (``safe_shield._io``; data only, no pickle)."""
        save_file(path, self.state_dict())

    def load(self, path: str | os.PathLike) -> None:
        """Restore a state written by :meth:`save`. The file is verified and decoded as data
        (it never runs code; else :class:`~safe_shield.errors.DamagedFileError`), must come
        from a wrapper with the same :meth:`fingerprint` (else
        :class:`~safe_shield.errors.StateMismatchError`) and every field must pass
        :meth:`load_state_dict`'s checks (else DamagedFileError naming the field)."""
        load_file(path, self.load_state_dict)

