"""`hybrid-impulse bench request-cost` steps a real app's world and calls the trivial handler, both
answering 200 (a smoke run at tiny sizes; its numbers are for the command)."""
import asyncio
import json

from bench.request_cost import call, measure
from cli.main import main
from service.app import create_app
from service.settings import Settings


def test_the_bench_runs_end_to_end(capsys):
    assert main(["bench", "request-cost", "--scene", "bomb_box", "--rounds", "1", "--calls", "2"]) == 0
    assert "trivial / ours" in capsys.readouterr().out


def test_its_calls_reach_the_app_as_uvicorn_hands_them_over(tmp_path):
    async def run():
        app = create_app(Settings(data_dir=tmp_path))
        async with app.router.lifespan_context(app):
            status, made = await call(app, "POST", "/v1/worlds", b'{"scene": "bomb_box", "solver": "analytic"}')
            world = json.loads(made)["world_id"]
            stepped = [await call(app, "POST", f"/v1/worlds/{world}/step", b'{"steps": 3}') for _ in range(2)]
            missing = await call(app, "POST", "/v1/worlds/nothing/step", b'{"steps": 1}')
        return status, [(s, json.loads(b)["step"]) for s, b in stepped], missing[0]

    assert asyncio.run(run()) == (201, [(200, 3), (200, 6)], 404)


def test_the_measure_gives_both_sides(tmp_path):
    us = asyncio.run(measure("bomb_box", "analytic", 1, 2, tmp_path))
    assert set(us) == {"ours", "trivial"} and all(v > 0 for v in us.values())
