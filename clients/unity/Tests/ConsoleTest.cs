// Console test of the C# client against a live xrloc server: `mono ConsoleTest.exe ws://HOST:PORT/v1/stream`
// (or XRLOC_URL). Checks the hello, fixes in the Unity frame, clock sync, prediction, subscriptions
// (query and message) and the XrlocTracker MonoBehaviour driven as Unity would (OnEnable, LateUpdate).
using System;
using System.Collections.Generic;
using System.Reflection;
using System.Threading;
using Xrloc;

static class ConsoleTest
{
    static int passed, failed;

    static void Check(bool ok, string what)
    {
        if (ok) { passed++; Console.WriteLine("ok   " + what); }
        else { failed++; Console.WriteLine("FAIL " + what); }
    }

    static bool WaitFor(Func<bool> cond, double seconds)
    {
        var end = DateTime.UtcNow.AddSeconds(seconds);
        while (DateTime.UtcNow < end) { if (cond()) return true; Thread.Sleep(20); }
        return cond();
    }

    static int Main(string[] args)
    {
        string url = args.Length > 0 ? args[0] : Environment.GetEnvironmentVariable("XRLOC_URL");
        if (string.IsNullOrEmpty(url)) { Console.WriteLine("usage: ConsoleTest.exe ws://HOST:PORT/v1/stream (or XRLOC_URL)"); return 2; }
        try { Run(url); }
        catch (Exception e) { failed++; Console.WriteLine("FAIL unexpected " + e); }
        Console.WriteLine(passed + " passed, " + failed + " failed");
        return failed == 0 ? 0 : 1;
    }

    static void Run(string url)
    {
        using (var c = new XrlocClient(url, "unity"))
        {
            c.Start();
            Check(WaitFor(() => c.Hello != null && c.TagsSeen().Count >= 2 && c.Fixes > 50, 60), "hello and fixes of two tags or more");
            var hello = c.Hello;
            Check(Json.S(Json.Get(hello, "protocol")) == "xrloc/1", "protocol xrloc/1");
            var frame = Json.O(Json.Get(hello, "frame"));
            Check(Json.S(Json.Get(frame, "name")) == "unity" && Json.S(Json.Get(frame, "handedness")) == "left", "unity frame, left-handed");
            double tagZ = Json.D(Json.Get(Json.O(Json.Get(Json.O(Json.Get(hello, "array")), "room")), "tag_z"));
            string tag = c.TagsSeen()[0];
            Fix f;
            c.TryGetLatest(tag, out f);
            Check(Math.Abs(f.Pos.Y - tagZ) < 1e-6, "y is the room's tag height (" + f.Pos + ")");
            Check(f.Cov[4] > 0 && f.Cov[0] > 0 && f.Cov[1] == f.Cov[3], "3x3 covariance, symmetric, y variance from the tag height");
            Check(f.Receivers >= 3 && f.TUs < f.SentUs && f.Seq > 0 && f.Frame > 0, "quality, times and counters");
            Check(WaitFor(() => c.Sync.Count >= 3, 10), "clock sync pongs");
            double off = c.ClockOffsetUs.Value, rtt = c.ClockRttUs.Value;
            Console.WriteLine("     clock offset " + off.ToString("F0") + " us, round trip " + rtt.ToString("F0") + " us");
            // the hello's server time, read on arrival, is a coarse offset, late by one trip and by
            // Mono's JIT on the first message (tens of ms): a wrong unit or sign would be far beyond
            double coarse = Json.D(Json.Get(hello, "server_time_us")) - c.HelloReceivedUs;
            Console.WriteLine("     offset from the hello " + coarse.ToString("F0") + " us");
            Check(Math.Abs(off - coarse) <= rtt / 2 + 200000 && coarse <= off + rtt / 2 + 1000,
                  "offset agrees with the hello's server time (which is never early)");
            Vec3 p;
            c.TryGetLatest(tag, out f);
            c.TryPredict(tag, out p, f.TUs + 50000);
            Check(Math.Abs(p.X - (f.Pos.X + 0.05 * f.Vel.X)) < 1e-9 && Math.Abs(p.Z - (f.Pos.Z + 0.05 * f.Vel.Z)) < 1e-9, "prediction by velocity");
            c.TryPredict(tag, out p, f.TUs + 5e6);
            Check(Math.Abs(p.X - (f.Pos.X + 0.1 * f.Vel.X)) < 1e-9, "prediction capped at 100 ms");

            using (var one = new XrlocClient(url, "unity", new[] { tag }, 10.0))
            {
                one.Start();
                Check(WaitFor(() => one.Fixes > 3, 20), "a subscription by query (one tag, 10 Hz)");
                long n0 = one.Fixes;
                var t0 = DateTime.UtcNow;
                Thread.Sleep(2000);
                double rate = (one.Fixes - n0) / (DateTime.UtcNow - t0).TotalSeconds;
                Console.WriteLine("     one tag at " + rate.ToString("F1") + " Hz");
                var seen = one.TagsSeen();
                Check(seen.Count == 1 && seen[0] == tag && rate > 6 && rate < 14, "only that tag, about 10 Hz");
                one.Subscribe(frame: "unreal", allTags: true).Wait();
                string subscribed = null;
                WaitFor(() => { one.DispatchEvents(m => { if (Json.S(Json.Get(m, "type")) == "subscribed") subscribed = Json.S(Json.Get(m, "frame")); }); return subscribed != null; }, 5);
                Check(subscribed == "unreal", "a subscribe message, answered with what was granted");
                Check(WaitFor(() => one.TagsSeen().Count >= 2 && one.TryGetLatest(tag, out f) && Math.Abs(f.Pos.Z - 100 * tagZ) < 1e-6 && Math.Abs(f.Pos.X) > 1, 10),
                      "then every tag, in Unreal's centimetres (z up)");
            }

            // the MonoBehaviour, driven as Unity drives it
            var tracker = new XrlocTracker();
            tracker.url = url;
            tracker.tagId = tag;
            tracker.module = new UnityEngine.Transform();
            tracker.module.offset = new UnityEngine.Vector3(10f, 0f, 0f);
            var flags = BindingFlags.NonPublic | BindingFlags.Instance;
            typeof(XrlocTracker).GetMethod("OnEnable", flags).Invoke(tracker, null);
            Func<bool> placed = () =>
            {
                typeof(XrlocTracker).GetMethod("LateUpdate", flags).Invoke(tracker, null);
                var pos = tracker.transform.position;
                return pos.x > 9f && Math.Abs(pos.y - tagZ) < 1e-4;
            };
            Check(WaitFor(placed, 20), "XrlocTracker places its transform in LateUpdate, relative to the module (" + tracker.transform.position + ")");
            typeof(XrlocTracker).GetMethod("OnDisable", flags).Invoke(tracker, null);
            Check(tracker.Client == null, "XrlocTracker stops its client in OnDisable");
        }
    }
}
