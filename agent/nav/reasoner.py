"""The reasoner: `Explore` or `Approach`, and a landmark, from the goal and what the map holds.

`RuleReasoner` (the default, offline): approach the goal when the map holds it with confidence at
least `min_confidence`, else explore toward the landmark most often found with the goal
(`COMPANIONS`) if the map has one. `LlmReasoner` asks any OpenAI-compatible chat endpoint
(`POST <base_url>/chat/completions`), with a prompt built from the goal and the classes in the
map, for a JSON answer `{"action": "Explore" | "Approach", "landmark": "<class or null>"}`; on a
timeout, an error or an answer that is not that, it falls back to the rule.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass

log = logging.getLogger("tcsm.agent.nav.reasoner")

COMPANIONS = {
    "chair": ("table", "desk"),
    "bed": ("nightstand", "dresser"),
    "plant": ("sofa", "shelf"),
    "toilet": ("sink", "bathtub", "shower"),
    "tv_monitor": ("sofa", "cabinet", "desk"),
    "sofa": ("tv_monitor", "table"),
}


@dataclass(frozen=True)
class Decision:
    action: str  # "Explore" or "Approach"
    landmark: str | None
    source: str  # "rule" or "llm"


class RuleReasoner:
    def __init__(self, min_confidence: float = 0.5) -> None:
        self.min_confidence = min_confidence

    def decide(self, goal: str, classes_in_map: dict[str, float]) -> Decision:
        """`classes_in_map`: class name -> the best confidence the map holds for it."""
        if classes_in_map.get(goal, 0.0) >= self.min_confidence:
            return Decision("Approach", goal, "rule")
        landmark = next(
            (
                c
                for c in COMPANIONS.get(goal, ())
                if classes_in_map.get(c, 0.0) >= self.min_confidence
            ),
            None,
        )
        return Decision("Explore", landmark, "rule")


class LlmReasoner:
    """An OpenAI-compatible chat model, with the rule to fall back on."""

    def __init__(
        self,
        base_url: str,
        model: str,
        *,
        api_key: str | None = None,
        timeout_s: float = 10.0,
        fallback: RuleReasoner | None = None,
    ) -> None:
        import httpx

        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model = model
        self.fallback = fallback or RuleReasoner()
        headers = {"authorization": f"Bearer {api_key}"} if api_key else {}
        self.client = httpx.Client(timeout=timeout_s, headers=headers)
        self.failures = 0

    def prompt(self, goal: str, classes_in_map: dict[str, float]) -> list[dict]:
        seen = ", ".join(
            f"{c} ({conf:.2f})" for c, conf in sorted(classes_in_map.items(), key=lambda kv: -kv[1])
        )
        return [
            {
                "role": "system",
                "content": "You guide a home robot that searches for objects. Answer with JSON "
                "only: "
                '{"action": "Explore" or "Approach", "landmark": a class name or null}.',
            },
            {
                "role": "user",
                "content": f"Goal: find a {goal}. The robot's shared map holds (class, best "
                f"confidence): {seen or 'nothing yet'}. Approach the goal if the map holds it "
                "confidently; otherwise explore, toward a landmark that is usually near it.",
            },
        ]

    def decide(self, goal: str, classes_in_map: dict[str, float]) -> Decision:
        try:
            response = self.client.post(
                self.url,
                json={
                    "model": self.model,
                    "temperature": 0,
                    "messages": self.prompt(goal, classes_in_map),
                },
            )
            response.raise_for_status()
            content = response.json()["choices"][0]["message"]["content"]
            answer = json.loads(content.strip().removeprefix("```json").removesuffix("```"))
            action = answer["action"]
            landmark = answer.get("landmark")
            if action not in ("Explore", "Approach") or (
                landmark is not None and not isinstance(landmark, str)
            ):
                raise ValueError(f"not an answer: {answer!r}")
            return Decision(action, landmark, "llm")
        except Exception as error:  # noqa: BLE001 - any failure of the model falls back to the rule
            self.failures += 1
            log.warning("the LLM reasoner failed (%s); using the rule", error)
            return self.fallback.decide(goal, classes_in_map)
