"""The fixtures of the package's tests (helpers.py holds them with the rest of what the
test files share): a user's env module (count_env) and misbehaving envs (hostile)."""
from geppo_lab.tests.helpers import count_env, hostile    # noqa: F401 (pytest finds fixtures by name here)
