"""openpi's chunk lengths (50, 25, 10 steps): a bundle built by `forewarn bundle build` from labels one
chunk long serves them through the proxy. One world model (tiny preset) is trained at the first build;
the others reuse it (--world-model) and train only their narrator at their horizon."""

from __future__ import annotations

import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from cli.main import main as forewarn
from tests.lm.lerobot_layout import write_lerobot
from tests.lm.test_bundle_build import NARRATIONS, build_args
from tests.openpi.policies import Chunks, libero_observation

HORIZONS = (10, 25, 50)


@pytest.fixture(scope="module")
def built(tiny_dir, tmp_path_factory):
    """horizon -> bundle directory, each built from the same dataset with labels of that length."""
    root = tmp_path_factory.mktemp("robot")
    write_lerobot(root / "my_arm", "v3.0", episodes=8, per_file=4)
    bundles, first_work = {}, None
    for h in HORIZONS:
        labels = root / f"labels_{h}.csv"
        labels.write_text("episode,start,end,narration\n" + "".join(f"{e},0,{h},{NARRATIONS[e % 3]}\n"
                                                                    for e in range(8)))
        work = root / f"work_{h}"
        extra = ["--verifier-from", str(tiny_dir), "--wm-steps", "1"]
        if first_work is not None:
            extra += ["--world-model", str(first_work / "world_model")]
        assert forewarn(build_args(root / "my_arm", labels, root / f"bundle_{h}", work, tiny_dir, *extra)) == 0
        first_work = first_work or work
        bundles[h] = root / f"bundle_{h}"
    return bundles


@pytest.mark.parametrize("horizon", HORIZONS)
def test_a_bundle_built_at_the_robots_chunk_length_steers_its_chunks(built, horizon, servers, rng):
    from models.bundle import Bundle
    from service.openpi.steering import InProcess

    assert Bundle.read_manifest(built[horizon])["action"]["horizon"] == horizon
    target = InProcess(str(built[horizon]), threshold=0.0)
    try:
        proxy = servers.proxy([servers.upstream(Chunks(horizon=horizon)).url], target)
        answer = WebsocketClientPolicy(proxy.url).infer(libero_observation(rng))
        assert answer["actions"].shape == (horizon, 8)
        entry = answer["forewarn"]  # steered (narrations of a 1-epoch narrator may be empty strings)
        assert entry["fallback"] is False and entry["narrations"]
        assert all(isinstance(n, str) for n in entry["narrations"])
    finally:
        target.close()
