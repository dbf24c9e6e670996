"""DelayedHalfCheetah (section 5.2): HalfCheetah with its reward released every 20 steps.

Importing this module registers DelayedHalfCheetah-v4 and DelayedHalfCheetah-v5 with gymnasium.
"""
import gymnasium as gym


class DelayedReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Zero reward, except every `delay` steps and at the episode's end (termination or
    truncation), when the sum accumulated since the last release is returned. Observations,
    terminations and truncations pass through; an episode's return is unchanged.

    It must wrap the time limit, or the reward held at a truncation is lost."""

    def __init__(self, env, delay=20):
        gym.utils.RecordConstructorArgs.__init__(self, delay=delay)
        gym.Wrapper.__init__(self, env)
        if delay < 1:
            raise ValueError(f"delay must be >= 1, got {delay}")
        self.delay, self._held, self._t = delay, 0.0, 0

    def reset(self, **kwargs):
        self._held, self._t = 0.0, 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._held += float(reward)
        self._t += 1
        if self._t % self.delay == 0 or terminated or truncated:
            reward, self._held = self._held, 0.0
        else:
            reward = 0.0
        return obs, reward, terminated, truncated, info


# The plain HalfCheetah spec plus DelayedReward as an additional wrapper: gymnasium applies those
# outside its TimeLimit, also when gymnasium.make(..., max_episode_steps=N) overrides the limit.
for _version in ("v4", "v5"):
    if f"DelayedHalfCheetah-{_version}" not in gym.registry:
        _base = gym.spec(f"HalfCheetah-{_version}")
        gym.register(f"DelayedHalfCheetah-{_version}", entry_point=_base.entry_point, kwargs=_base.kwargs,
                     max_episode_steps=_base.max_episode_steps,
                     additional_wrappers=(gym.envs.registration.WrapperSpec(
                         "DelayedReward", f"{__name__}:DelayedReward", {"delay": 20}),))
