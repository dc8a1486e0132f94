#!/usr/bin/env python3
"""Sets one `meta` field of a model card in both places the project keeps it.

A model folder holds `model.json` and `model.safetensors`, and the safetensors header carries
the same card under the `vips.card` metadata key (the embedded default weights are loaded
from that copy). Session 19 used this to write `ddim_plan_shift` into the shipped allfs9 card
without retraining (first 0.4, then 1 once the fs9s1 dev run had been scored):

    python3 models/experiments/session19/set_card_field.py models/weights/default ddim_plan_shift 1.0

The tensor data is copied unchanged; only the header's length and text change. `model.json`
is rewritten with Python's number formatting (1e-05 for 0.00001), which reads back the same.
"""
import json
import struct
import sys


def main() -> None:
    folder, field, value = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    st_path = f"{folder}/model.safetensors"
    raw = open(st_path, "rb").read()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + n])
    card = json.loads(header["__metadata__"]["vips.card"])
    card["meta"][field] = value
    header["__metadata__"]["vips.card"] = json.dumps(card, separators=(",", ":"), ensure_ascii=False)
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (-len(text) % 8)  # keep the data 8-byte aligned
    with open(st_path, "wb") as f:
        f.write(struct.pack("<Q", len(text)) + text + raw[8 + n :])
    json_path = f"{folder}/model.json"
    pretty = json.load(open(json_path))
    pretty["meta"][field] = value
    with open(json_path, "w") as f:
        f.write(json.dumps(pretty, indent=2, ensure_ascii=False) + "\n")
    assert pretty == card, "model.json and the embedded card differ in other fields"


if __name__ == "__main__":
    main()
