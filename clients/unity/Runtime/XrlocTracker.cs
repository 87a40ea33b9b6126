// Drop on a GameObject: it follows one xrloc tag. Positions come in Unity's frame (left-handed,
// y up, metres; docs/stream.md of xrloc) and are placed relative to `module`, the transform of the
// xrloc module in your scene (its origin and yaw), or in world space without one.
using UnityEngine;

namespace Xrloc
{
    public class XrlocTracker : MonoBehaviour
    {
        [Tooltip("ws://HOST:8000/v1/stream of the xrloc server")]
        public string url = "ws://127.0.0.1:8000/v1/stream";
        [Tooltip("EUI-64 (16 hex digits) or name of the tag to follow")]
        public string tagId = "";
        [Tooltip("The stream token, when the server needs one ([server] stream_token)")]
        public string token = "";
        [Tooltip("Extrapolate to the render time with the tag's velocity (at most 100 ms)")]
        public bool predict = true;
        [Tooltip("Where the xrloc module is in the scene; empty: positions are world positions")]
        public Transform module;
        [Tooltip("Cap the tag's fix rate (Hz); 0: every fix")]
        public float maxRateHz = 0f;

        public XrlocClient Client { get; private set; }
        string resolved;

        void OnEnable()
        {
            string[] tags = string.IsNullOrEmpty(tagId) ? null : new[] { tagId };
            Client = new XrlocClient(url, "unity", tags, maxRateHz > 0 ? (double?)maxRateHz : null,
                                     string.IsNullOrEmpty(token) ? null : token);
            resolved = tagId.Replace(":", "").Replace("-", "").ToLowerInvariant();
            Client.Start();
        }

        void OnDisable()
        {
            if (Client != null) Client.Dispose();
            Client = null;
        }

        // After the game's Update: the pose is as fresh as it can be when the frame is drawn.
        void LateUpdate()
        {
            if (Client == null) return;
            Client.DispatchEvents(OnMessage);
            Fix fix;
            if (!Client.TryGetLatest(resolved, out fix))
            {
                var seen = Client.TagsSeen();  // a name resolves on the server: take the one tag it streams
                if (seen.Count != 1) return;
                resolved = seen[0];
                if (!Client.TryGetLatest(resolved, out fix)) return;
            }
            Vec3 p = fix.Pos;
            if (predict) Client.TryPredict(resolved, out p);
            var local = new Vector3((float)p.X, (float)p.Y, (float)p.Z);
            transform.position = module != null ? module.TransformPoint(local) : local;
        }

        void OnMessage(System.Collections.Generic.Dictionary<string, object> m)
        {
            string type = Json.S(Json.Get(m, "type"));
            if (type == "error")
                Debug.LogWarning("xrloc: " + Json.S(Json.Get(m, "code")) + ": " + Json.S(Json.Get(m, "message")));
            else if (type == "tag")
                Debug.Log("xrloc: tag " + Json.S(Json.Get(m, "tag")) + " " + Json.S(Json.Get(m, "event")));
        }
    }
}
