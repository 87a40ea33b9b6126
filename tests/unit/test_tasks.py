"""TaskSet: an essential task that ends on its own is reported; the ends that close() causes are not."""

import asyncio

from server.tasks import TaskSet


async def test_the_end_of_an_essential_task_is_reported_once_with_its_cause():
    ended: list[tuple[str, object]] = []
    tasks = TaskSet("t", on_essential_end=lambda name, exc: ended.append((name, exc)))
    gate = asyncio.Event()

    async def crash():
        await gate.wait()
        raise ValueError("boom")

    async def finish():
        await gate.wait()

    async def forever():
        await asyncio.Event().wait()

    tasks.spawn("crash", crash(), essential=True)
    tasks.spawn("finish", finish(), essential=True)
    tasks.spawn("helper", finish())  # not essential: its end is nobody's business
    tasks.spawn("forever", forever(), essential=True)
    gate.set()
    for _ in range(5):
        await asyncio.sleep(0)
    assert [n for n, _ in ended] == ["t:crash", "t:finish"]
    assert isinstance(ended[0][1], ValueError) and ended[1][1] is None and tasks.crashes == 1
    await tasks.close()  # cancels "forever": a stop, not a failure
    assert len(ended) == 2 and len(tasks) == 0
