"""Tags that join on their own and leave are forgotten, in memory and in the store; registered tags
keep their record. Against a real SQLite store."""

import asyncio

from server.records import TagAssignment
from server.store import Store
from server.tags import TagService


async def test_tags_that_joined_on_their_own_are_forgotten_when_they_go(tmp_path):
    store = await asyncio.to_thread(Store.open, str(tmp_path))
    tags = TagService(join="open")
    await tags.load(store)
    try:
        await tags.create_tag("70b3d5499a1c0001", name="headset", rate_hz=50.0, enabled=True)
        for i in range(200):  # a neighbourhood's worth of LoRa senders, each joining and timing out
            eui = f"{0x1000000 + i:016x}"
            tags.assignment_changed(TagAssignment(eui, i % 200, 20, i % 250 + 1, 50.0, 1))
            tags.tag_removed(eui)
        tags.assignment_changed(TagAssignment("70b3d5499a1c0001", 3, 20, 7, 50.0, 1))
        tags.tag_removed("70b3d5499a1c0001")  # a registered tag that timed out keeps its record
        await tags.writes_committed()
        assert tags.known == 1 and tags.assigned == 0
        assert [t.eui for t in await store.call(store.tags)] == ["70b3d5499a1c0001"]
        assert await store.call(store.assignments) == []
        assert (await tags.get_tag("70b3d5499a1c0001"))["name"] == "headset"
    finally:
        await asyncio.to_thread(store.close)
