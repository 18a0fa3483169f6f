"""The tensordict keys of PRISE's modules (stage I codes, the token policy, the acting chain's carried state)."""
from __future__ import annotations

from torchrl_skills import keys


#: z_t, the transformer latent of the observation history ([*B, (T,) D]).
PRISE_LATENT = ("prise", "latent")
#: The action code of each step (int64 [*B, (T,)]): the quantiser's in training, the buffer's while acting.
PRISE_CODE = ("prise", "code")
#: Token-policy logits over the BPE vocabulary ([*B, (T,) V]).
PRISE_TOKEN_LOGITS = ("prise", "token_logits")
#: The token the policy picks at each step (int64 [*B]); played only where :data:`PRISE_REFILL` is True.
PRISE_TOKEN = ("prise", "token")
#: True where the code buffer was empty and refilled from :data:`PRISE_TOKEN` (bool [*B]).
PRISE_REFILL = ("prise", "refill")
#: Decoder head parameters, by :class:`~torchrl_skills.modules.heads.GMMGripperDistribution` argument name.
PRISE_DIST = {
    "logits": ("prise", "dist", "logits"),
    "loc": ("prise", "dist", "loc"),
    "scale": ("prise", "dist", "scale"),
    "gripper_logits": ("prise", "dist", "gripper_logits"),
}
#: The last ``history - 1`` step features carried while acting ([*B, history - 1, F]) and which are real ([*B, history - 1]).
PRISE_HISTORY = (keys.RECURRENT_STATE, "prise_history")
PRISE_HISTORY_MASK = (keys.RECURRENT_STATE, "prise_history_mask")
#: Codes still to play, as code + 1 with 0 = empty slot (int64 [*B, max_token_length]); all zeros = empty buffer.
PRISE_CODE_BUFFER = (keys.RECURRENT_STATE, "prise_codes")
