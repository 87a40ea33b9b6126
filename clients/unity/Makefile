# make -C clients/unity test: compile the C# core (and XrlocTracker against test stubs of UnityEngine)
# with Mono's mcs and run the console test against a live xrloc: XRLOC_URL=ws://HOST:PORT/v1/stream,
# or, without it, an `xrloc demo` this target starts on a free port and stops again.
MCS    ?= mcs
MONO   ?= mono
BUILD  := build
APT    := $(shell [ "$$(id -u)" = 0 ] || echo sudo) apt-get
XRLOC  ?= $(firstword $(wildcard $(CURDIR)/../../.venv/bin/xrloc) xrloc)
CORE   := Runtime/Json.cs Runtime/XrlocClient.cs
TEST   := Runtime/XrlocTracker.cs Tests/UnityStubs.cs Tests/ConsoleTest.cs

.PHONY: test build mono clean

test: $(BUILD)/ConsoleTest.exe
	@if [ -n "$$XRLOC_URL" ]; then $(MONO) $(BUILD)/ConsoleTest.exe "$$XRLOC_URL"; \
	else ./Tests/with-demo.sh "$(XRLOC)" $(MONO) $(BUILD)/ConsoleTest.exe; fi

build: $(BUILD)/Xrloc.dll

# Debian's Mono (mono-mcs: the compiler, mono-runtime: the VM; System.dll carries ClientWebSocket)
mono:
	@command -v $(MCS) >/dev/null 2>&1 && command -v $(MONO) >/dev/null 2>&1 || { \
	  echo "Mono missing (C# client test): installing Debian's mono-mcs and mono-runtime"; \
	  $(APT) update -qq && DEBIAN_FRONTEND=noninteractive $(APT) install -y -qq mono-mcs mono-runtime; }

$(BUILD)/Xrloc.dll: $(CORE) | mono
	@mkdir -p $(BUILD)
	$(MCS) -nologo -warnaserror -target:library -out:$@ -r:System.dll $(CORE)

$(BUILD)/ConsoleTest.exe: $(CORE) $(TEST) | mono
	@mkdir -p $(BUILD)
	$(MCS) -nologo -warnaserror -out:$@ -r:System.dll $(CORE) $(TEST)

clean:
	rm -rf $(BUILD)
