//! Keyword-by-keyword tests of the compiler and every refusal path.

use serde_json::json;

use super::test_util::{assert_language, checker, checker_with, error_of};
use super::*;

fn unsupported_at(schema: serde_json::Value, keyword: &str, pointer: &str) {
    match error_of(schema.clone()) {
        Error::UnsupportedSchemaKeyword {
            keyword: k,
            pointer: p,
        } => {
            assert_eq!((k.as_str(), p.as_str()), (keyword, pointer), "{schema}")
        }
        other => panic!("{schema}: expected UnsupportedSchemaKeyword, got {other:?}"),
    }
}

fn invalid_at(schema: serde_json::Value, pointer: &str) {
    match error_of(schema.clone()) {
        Error::InvalidSchema { pointer: p, .. } => assert_eq!(p, pointer, "{schema}"),
        other => panic!("{schema}: expected InvalidSchema, got {other:?}"),
    }
}

#[test]
fn scalar_types_and_type_lists() {
    assert_language(json!({"type": "null"}), &["null"], &["1", "\"null\""]);
    assert_language(
        json!({"type": "boolean"}),
        &["true", "false"],
        &["null", "1"],
    );
    assert_language(
        json!({"type": "integer"}),
        &["0", "-12", "9223372036854775807"],
        &["1.5", "01", "1e2", "-"],
    );
    assert_language(
        json!({"type": "number"}),
        &["0", "-1.25", "3e10", "1E-5"],
        &["1.", ".5", "NaN", "1e400"],
    );
    assert_language(
        json!({"type": "string"}),
        &[r#""""#, r#""a\u00e9\n""#],
        &["a", "\"a"],
    );
    assert_language(
        json!({"type": ["string", "null"]}),
        &["null", r#""x""#],
        &["1", "[]"],
    );
}

#[test]
fn untyped_schemas_accept_any_value_to_a_depth() {
    let check = checker(json!({}));
    for yes in [
        "null",
        "1",
        r#""s""#,
        "[1,[2]]",
        r#"{"a":{"b":1}}"#,
        "[[]]",
        "[[1]]",
    ] {
        assert!(check(yes), "{yes}");
    }
    assert!(!check("[[[1]]]") && !check(r#"{"a":{"b":[1]}}"#));
    let shallow = checker_with(
        json!(true),
        &SchemaOptions::default().with_any_value_depth(0),
    );
    assert!(shallow("1") && !shallow("[1]"));
    // Keywords of other types do not restrict a value.
    assert_language(
        json!({"minLength": 2}),
        &["1", r#""ab""#, "[]"],
        &[r#""a""#],
    );
}

#[test]
fn properties_keep_order_and_optional_ones_may_be_absent() {
    let schema = json!({
        "type": "object",
        "properties": {"a": {"type": "integer"}, "b": {"type": "string"}, "c": {"type": "null"}},
        "required": ["b"],
        "additionalProperties": false
    });
    assert_language(
        schema,
        &[
            r#"{"b":"x"}"#,
            r#"{"a":1,"b":"x"}"#,
            r#"{"a":1,"b":"x","c":null}"#,
            r#"{"b":"x","c":null}"#,
        ],
        &[
            r#"{}"#,
            r#"{"a":1}"#,
            r#"{"b":"x","a":1}"#,
            r#"{"b":"x","d":1}"#,
            r#"{"a":1,,"b":"x"}"#,
        ],
    );
    let all_optional = json!({"properties": {"a": {"const": 1}, "b": {"const": 2}}, "additionalProperties": false, "type": "object"});
    assert_language(
        all_optional,
        &["{}", r#"{"a":1}"#, r#"{"b":2}"#, r#"{"a":1,"b":2}"#],
        &[r#"{,"b":2}"#, r#"{"a":1,}"#],
    );
}

#[test]
fn many_optional_properties_take_every_ordered_subset_and_nothing_else() {
    // Eleven members: more than the chain's links, so they are written in blocks of two.
    let names: Vec<String> = (0..11).map(|i| format!("p{i}")).collect();
    let properties: serde_json::Map<String, serde_json::Value> = names
        .iter()
        .map(|n| (n.clone(), json!({"type": "integer"})))
        .collect();
    let closed = checker(
        json!({"type": "object", "properties": properties.clone(), "additionalProperties": false}),
    );
    let open = checker(
        json!({"type": "object", "properties": properties, "additionalProperties": {"type": "boolean"}}),
    );
    let object = |members: &[String]| format!("{{{}}}", members.join(","));
    for subset in 0u32..1 << names.len() {
        let members: Vec<String> = (0..names.len())
            .filter(|i| subset & (1 << i) != 0)
            .map(|i| format!("\"{}\":{i}", names[i]))
            .collect();
        let text = object(&members);
        assert!(closed(&text) && open(&text), "{text}");
        let mut extra = members.clone();
        extra.extend(["\"z\":true".to_string(), "\"y\":false".to_string()]);
        assert!(
            open(&object(&extra)) && !closed(&object(&extra)),
            "{extra:?}"
        );
        if members.len() >= 2 {
            let mut swapped = members.clone();
            swapped.swap(0, members.len() - 1);
            assert!(
                !closed(&object(&swapped)) && !open(&object(&swapped)),
                "{swapped:?}"
            );
            let mut repeated = members.clone();
            repeated.push(members[0].clone());
            assert!(!closed(&object(&repeated)), "{repeated:?}");
        }
    }
    assert!(open(r#"{"z":true}"#) && !open(r#"{"z":1}"#) && !open(r#"{"z":true,"p0":0}"#));
    assert!(!closed(r#"{,"p1":1}"#) && !closed(r#"{"p1":1,}"#));
}

#[test]
fn required_properties_not_listed_follow_the_listed_ones() {
    let schema = json!({"type": "object", "properties": {"a": {"type": "null"}}, "required": ["z"], "additionalProperties": {"type": "boolean"}});
    assert_language(
        schema,
        &[r#"{"z":true}"#, r#"{"a":null,"z":false}"#],
        &[r#"{"a":null}"#, r#"{"z":1}"#],
    );
    let impossible = json!({"type": "object", "required": ["z"], "additionalProperties": false});
    invalid_at(impossible, "");
}

#[test]
fn additional_properties_never_collide_with_listed_names() {
    let schema = json!({"type": "object", "properties": {"a": {"type": "integer"}}, "additionalProperties": {"type": "string"}});
    assert_language(
        schema,
        &[
            "{}",
            r#"{"a":1}"#,
            r#"{"a":1,"b":"x"}"#,
            r#"{"b":"x","ab":"y"}"#,
            r#"{"":"e"}"#,
        ],
        &[
            r#"{"a":"x"}"#,
            r#"{"b":1}"#,
            r#"{"a":1,"a":"x"}"#,
            r#"{"\u0061":"x"}"#,
        ],
    );
    let open = json!({"type": "object", "properties": {"a": {"type": "integer"}}});
    assert_language(
        open.clone(),
        &[r#"{"a":1,"b":[1,2]}"#],
        &[r#"{"a":1,"a":[1]}"#],
    );
    let closed = checker_with(
        open,
        &SchemaOptions::default().with_forbid_unlisted_properties(true),
    );
    assert!(closed(r#"{"a":1}"#) && !closed(r#"{"a":1,"b":2}"#));
}

#[test]
fn arrays_with_prefix_items_and_counts() {
    assert_language(
        json!({"type": "array", "items": {"type": "integer"}, "minItems": 1, "maxItems": 3}),
        &["[1]", "[1,2,3]"],
        &["[]", "[1,2,3,4]", r#"["a"]"#, "[1,]"],
    );
    assert_language(
        json!({"type": "array", "prefixItems": [{"type": "string"}, {"type": "null"}], "items": false}),
        &["[]", r#"["a"]"#, r#"["a",null]"#],
        &[r#"["a",null,1]"#, "[null]"],
    );
    assert_language(
        json!({"type": "array", "prefixItems": [{"type": "string"}], "items": {"type": "integer"}, "minItems": 2}),
        &[r#"["a",1]"#, r#"["a",1,2,3]"#],
        &[r#"["a"]"#, r#"["a","b"]"#],
    );
    assert_language(json!({"type": "array", "maxItems": 0}), &["[]"], &["[1]"]);
    invalid_at(json!({"type": "array", "minItems": 2, "maxItems": 1}), "");
}

#[test]
fn enum_and_const_keep_only_values_the_other_keywords_allow() {
    assert_language(
        json!({"enum": ["a", 1, null, {"k": [true]}, 2.5]}),
        &[r#""a""#, "1", "null", r#"{"k":[true]}"#, "2.5"],
        &[r#""b""#, "2", "1.0"],
    );
    assert_language(
        json!({"type": "string", "enum": ["a", "bcd", 3], "minLength": 2}),
        &[r#""bcd""#],
        &[r#""a""#, "3"],
    );
    assert_language(json!({"type": "integer", "const": 4.0}), &["4"], &["4.0"]);
    assert_language(json!({"const": "a\"b"}), &[r#""a\"b""#], &[r#""a"b""#]);
    invalid_at(json!({"type": "string", "const": 1}), "");
}

#[test]
fn local_references_and_bounded_recursion() {
    let schema = json!({
        "$defs": {"name": {"type": "string", "maxLength": 3}},
        "definitions": {"n": {"type": "integer", "minimum": 0}},
        "type": "object",
        "properties": {"a": {"$ref": "#/$defs/name"}, "b": {"$ref": "#/definitions/n"}},
        "additionalProperties": false
    });
    assert_language(
        schema,
        &[r#"{"a":"abc","b":0}"#],
        &[r#"{"a":"abcd"}"#, r#"{"b":-1}"#],
    );
    let tree = json!({
        "type": "object",
        "properties": {"v": {"type": "integer"}, "kids": {"type": "array", "items": {"$ref": "#"}}},
        "required": ["v"],
        "additionalProperties": false
    });
    let check = checker_with(
        tree.clone(),
        &SchemaOptions::default().with_max_recursion_depth(2),
    );
    assert!(check(r#"{"v":1,"kids":[{"v":2,"kids":[{"v":3}]}]}"#));
    assert!(!check(
        r#"{"v":1,"kids":[{"v":2,"kids":[{"v":3,"kids":[{"v":4}]}]}]}"#
    ));
}

#[test]
fn patterns_lengths_and_formats() {
    assert_language(
        json!({"type": "string", "pattern": "^[a-z]+-[0-9]{2}$"}),
        &[r#""ab-12""#],
        &[r#""ab-1""#, r#""Ab-12""#],
    );
    assert_language(
        json!({"type": "string", "pattern": "x"}),
        &[r#""axb""#, r#""x\n""#],
        &[r#""ab""#],
    );
    assert_language(
        json!({"type": "string", "minLength": 1, "maxLength": 2}),
        &[r#""a""#, r#""\u00e9\n""#],
        &[r#""""#, r#""abc""#],
    );
    assert_language(
        json!({"type": "string", "format": "date"}),
        &[r#""2024-02-29""#],
        &[r#""2023-02-29""#],
    );
    assert_language(
        json!({"type": "string", "format": "uuid", "maxLength": 36}),
        &[r#""123e4567-e89b-12d3-a456-426614174000""#],
        &[],
    );
    assert_language(
        json!({"type": "string", "pattern": "^ab?$", "maxLength": 2}),
        &[r#""ab""#],
        &[r#""abb""#],
    );
    // Formats only constrain strings.
    assert_language(json!({"type": "integer", "format": "int32"}), &["5"], &[]);
}

#[test]
fn integer_and_number_bounds() {
    assert_language(
        json!({"type": "integer", "minimum": -3, "exclusiveMaximum": 12}),
        &["-3", "0", "11"],
        &["-4", "12", "100", "-0.5"],
    );
    assert_language(
        json!({"type": "integer", "minimum": 1.5, "maximum": 3.5}),
        &["2", "3"],
        &["1", "4"],
    );
    assert_language(
        json!({"type": "integer", "exclusiveMinimum": 99}),
        &["100", "123456789"],
        &["99", "-1"],
    );
    assert_language(
        json!({"type": "number", "minimum": 0, "maximum": 1}),
        &["0", "1", "0.5", "0.000001"],
        &["-0.5", "1.5", "1e0", "0.0000001"],
    );
    assert_language(
        json!({"type": "number", "exclusiveMinimum": 0}),
        &["0.25", "7"],
        &["0", "-1"],
    );
    assert_language(
        json!({"type": "number", "minimum": -1.5, "exclusiveMaximum": 2.25}),
        &["-1.5", "0", "2.2", "2.249999", "1.50"],
        &["-1.6", "2.25", "2.250001", "2.2500001", "3"],
    );
    assert_language(
        json!({"type": "number", "exclusiveMaximum": -2}),
        &["-2.5", "-3"],
        &["-2", "-1.5"],
    );
}

#[test]
fn any_of_one_of_and_all_of() {
    assert_language(
        json!({"anyOf": [{"type": "integer"}, {"type": "string", "maxLength": 1}]}),
        &["1", r#""a""#],
        &[r#""ab""#, "null"],
    );
    // anyOf distributes over sibling keywords.
    assert_language(
        json!({"type": "string", "anyOf": [{"maxLength": 1}, {"format": "date"}]}),
        &[r#""a""#, r#""2020-01-01""#],
        &["1"],
    );
    assert_language(
        json!({"oneOf": [{"type": "null"}, {"const": 3}]}),
        &["null", "3"],
        &["4"],
    );
    let tagged = json!({"oneOf": [
        {"type": "object", "properties": {"kind": {"const": "a"}, "x": {"type": "integer"}}, "required": ["kind"], "additionalProperties": false},
        {"type": "object", "properties": {"kind": {"const": "b"}}, "required": ["kind"], "additionalProperties": false}
    ]});
    assert_language(
        tagged,
        &[r#"{"kind":"a","x":1}"#, r#"{"kind":"b"}"#],
        &[r#"{"kind":"b","x":1}"#],
    );
    // Disjoint by required keys: each branch requires a key the other does not allow.
    let by_keys = json!({"oneOf": [
        {"type": "object", "properties": {"a": {"type": "integer"}}, "required": ["a"], "additionalProperties": false},
        {"type": "object", "properties": {"b": {"type": "integer"}, "c": true}, "required": ["b"], "additionalProperties": false}
    ]});
    assert_language(
        by_keys,
        &[r#"{"a":1}"#, r#"{"b":2}"#, r#"{"b":2,"c":null}"#],
        &[r#"{"a":1,"b":2}"#, "{}", r#"{"c":1}"#],
    );
    // Not disjoint: an object with both keys satisfies both branches (one of them is open).
    unsupported_at(
        json!({"oneOf": [
            {"type": "object", "required": ["a"]},
            {"type": "object", "properties": {"a": true, "b": true}, "required": ["b"], "additionalProperties": false}
        ]}),
        "oneOf",
        "",
    );
    let merged = json!({"allOf": [
        {"type": "object", "properties": {"a": {"type": "integer"}}, "required": ["a"]},
        {"properties": {"b": {"type": "string"}, "a": {"minimum": 0}}, "required": ["b"]}
    ]});
    assert_language(
        merged,
        &[r#"{"a":1,"b":"x"}"#],
        &[r#"{"a":-1,"b":"x"}"#, r#"{"a":1}"#, r#"{"a":1}{"b":"x"}"#],
    );
    // A property one branch forbids through additionalProperties: false cannot be required by another.
    invalid_at(
        json!({"allOf": [{"type": "object", "properties": {"a": true}, "additionalProperties": false}, {"required": ["b"]}]}),
        "",
    );
}

#[test]
fn bounded_whitespace_between_tokens() {
    let schema = json!({"type": "object", "properties": {"a": {"type": "array", "items": {"type": "integer"}}}, "required": ["a"], "additionalProperties": false});
    let options = SchemaOptions::default().with_whitespace(Whitespace::Bounded { max: 2 });
    let check = checker_with(schema.clone(), &options);
    assert!(check(r#"{ "a" : [ 1 ,2 ] }"#));
    assert!(check(r#"{"a":[1]}"#));
    assert!(!check(r#"{   "a":[1]}"#));
    let compact = checker(schema);
    assert!(!compact(r#"{ "a":[1]}"#));
}

#[test]
fn boolean_schemas() {
    assert_language(
        json!({"type": "object", "properties": {"a": false, "b": true}, "required": ["b"]}),
        &[r#"{"b":[1]}"#],
        &[r#"{"a":1,"b":1}"#],
    );
    invalid_at(json!(false), "");
}

#[test]
fn annotations_are_ignored() {
    let schema = json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema", "$id": "https://x.invalid/s", "$comment": "c",
        "title": "t", "description": "d", "examples": [1], "default": 1, "deprecated": false, "readOnly": true,
        "writeOnly": false, "contentMediaType": "text/plain", "type": "integer", "uniqueItems": false
    });
    assert_language(schema, &["1"], &["\"1\""]);
}

#[test]
fn the_ambres_schemas_compile() {
    for text in [
        include_str!("../../../schemas/ambiguity.schema.json"),
        include_str!("../../../schemas/task_objects.schema.json"),
    ] {
        let re = schema_str_to_regex(text, &SchemaOptions::default()).unwrap();
        assert!(re.len() < 2000, "{re}");
    }
    let check = checker(
        serde_json::from_str(include_str!("../../../schemas/task_objects.schema.json")).unwrap(),
    );
    assert!(check(r#"{"task_objects":["banana","drawer"]}"#));
    assert!(!check(r#"{"task_objects":["banana"],"x":1}"#));
}

#[test]
fn refuses_keywords_that_change_validity() {
    for (keyword, value) in [
        ("uniqueItems", json!(true)),
        ("not", json!({"pattern": "a"})),
        ("multipleOf", json!(3)),
        ("propertyNames", json!({"maxLength": 2})),
        ("dependentRequired", json!({"a": ["b"]})),
        ("dependentSchemas", json!({"a": {}})),
        ("unevaluatedProperties", json!(false)),
        ("unevaluatedItems", json!(false)),
        ("$dynamicRef", json!("#meta")),
        ("dependencies", json!({"a": ["b"]})),
    ] {
        unsupported_at(
            json!({"properties": {"p": {keyword: value}}}),
            keyword,
            "/properties/p",
        );
    }
    unsupported_at(
        json!({"if": {"pattern": "a"}, "then": {"minLength": 1}}),
        "if",
        "",
    );
    unsupported_at(
        json!({"$ref": "https://example.com/other.json"}),
        "$ref",
        "",
    );
    // Formats we do not enforce and unknown keywords are refused only in strict mode.
    let strict_formats = SchemaOptions::default().with_strict_formats(true);
    assert!(matches!(
        schema_to_regex(&json!({"type": "string", "format": "hostname"}), &strict_formats),
        Err(Error::UnsupportedSchemaKeyword { keyword, .. }) if keyword == "format"
    ));
    let strict_keywords = SchemaOptions::default().with_strict_keywords(true);
    assert!(matches!(
        schema_to_regex(&json!({"properties": {"p": {"x-unknown": 1}}}), &strict_keywords),
        Err(Error::UnsupportedSchemaKeyword { keyword, pointer }) if keyword == "x-unknown" && pointer == "/properties/p"
    ));
    unsupported_at(json!({"type": "string", "pattern": "(?=a)"}), "pattern", "");
    unsupported_at(
        json!({"type": "string", "pattern": "a", "maxLength": 3}),
        "maxLength",
        "",
    );
    unsupported_at(
        json!({"type": "string", "format": "email", "minLength": 8}),
        "minLength",
        "",
    );
    unsupported_at(
        json!({"type": "string", "allOf": [{"pattern": "a"}, {"pattern": "b"}]}),
        "pattern",
        "/allOf/1",
    );
    unsupported_at(
        json!({"type": "string", "format": "date", "pattern": "a"}),
        "pattern",
        "",
    );
    unsupported_at(
        json!({"type": "number", "minimum": 0.1234567}),
        "minimum",
        "",
    );
    unsupported_at(
        json!({"type": "number", "exclusiveMaximum": 1e12}),
        "exclusiveMaximum",
        "",
    );
    unsupported_at(json!({"type": "integer", "maximum": 1e300}), "maximum", "");
    unsupported_at(
        json!({"oneOf": [{"type": "integer"}, {"type": "number"}]}),
        "oneOf",
        "",
    );
    unsupported_at(
        json!({"oneOf": [{"minLength": 1}, {"maxLength": 3}]}),
        "oneOf",
        "",
    );
}

#[test]
fn invalid_schemas_and_references() {
    invalid_at(json!({"$ref": "#/$defs/missing"}), "/$ref");
    invalid_at(json!({"$ref": "#nowhere"}), "/$ref");
    invalid_at(
        json!({"$defs": {"a": {"$ref": "#/$defs/b"}, "b": {"$ref": "#/$defs/a"}}, "$ref": "#/$defs/a"}),
        "/$defs/b/$ref",
    );
    invalid_at(json!({"$ref": "#"}), "/$ref");
    invalid_at(json!({"type": "strin"}), "/type");
    invalid_at(json!({"minLength": -1}), "/minLength");
    invalid_at(json!({"maxItems": "3"}), "/maxItems");
    invalid_at(json!({"required": ["a", "a"]}), "/required");
    invalid_at(json!({"required": "a"}), "/required");
    invalid_at(json!({"properties": []}), "/properties");
    invalid_at(json!({"properties": {"a": 3}}), "/properties/a");
    invalid_at(json!({"items": []}), "/items");
    invalid_at(json!({"anyOf": []}), "/anyOf");
    invalid_at(json!({"enum": 3}), "/enum");
    invalid_at(json!({"minimum": "0"}), "/minimum");
    invalid_at(json!({"pattern": "(a"}), "/pattern");
    invalid_at(json!({"type": "string", "pattern": 1}), "/pattern");
    invalid_at(json!(3), "");
    match schema_str_to_regex("{\"type\": ", &SchemaOptions::default()) {
        Err(Error::InvalidSchema { pointer, .. }) => assert_eq!(pointer, ""),
        other => panic!("expected InvalidSchema, got {other:?}"),
    }
}

#[test]
fn limits_are_enforced() {
    let needs_depth = json!({
        "$defs": {"list": {"type": "object", "properties": {"next": {"$ref": "#/$defs/list"}}, "required": ["next"]}},
        "$ref": "#/$defs/list"
    });
    match schema_to_regex(&needs_depth, &SchemaOptions::default()) {
        Err(Error::LimitExceeded { limit, .. }) => assert_eq!(limit, "max_recursion_depth"),
        other => panic!("expected max_recursion_depth, got {other:?}"),
    }
    let wide = json!({"type": "object", "properties": {"a": {"type": "string", "format": "date-time"}, "b": {"type": "string", "format": "date-time"}}});
    match schema_to_regex(&wide, &SchemaOptions::default().with_max_regex_bytes(500)) {
        Err(Error::LimitExceeded { limit, .. }) => assert_eq!(limit, "max_regex_bytes"),
        other => panic!("expected max_regex_bytes, got {other:?}"),
    }
    // A long chain of references (flat JSON, deep expansion) is a limit, not a stack overflow.
    let mut defs = serde_json::Map::new();
    for i in 0..1000 {
        defs.insert(
            format!("d{i}"),
            json!({"$ref": format!("#/$defs/d{}", i + 1)}),
        );
    }
    defs.insert("d1000".into(), json!({"type": "null"}));
    match schema_to_regex(
        &json!({"$defs": defs, "$ref": "#/$defs/d0"}),
        &SchemaOptions::default(),
    ) {
        Err(Error::LimitExceeded { limit, .. }) => assert_eq!(limit, "max_recursion_depth"),
        other => panic!("expected max_recursion_depth, got {other:?}"),
    }
    let mut deep = json!({"type": "integer"});
    for _ in 0..40 {
        deep = json!({"type": "object", "properties": {"a": deep}, "required": ["a"], "additionalProperties": false});
    }
    assert!(schema_to_regex(&deep, &SchemaOptions::default()).is_ok());
    let branches: Vec<_> = (0..4)
        .map(|i| json!({"anyOf": [{"minimum": i}, {"maximum": i}]}))
        .collect();
    match schema_to_regex(
        &json!({"type": "integer", "allOf": branches}),
        &SchemaOptions::default().with_max_schema_nodes(40),
    ) {
        Err(Error::LimitExceeded { limit, .. }) => assert_eq!(limit, "max_schema_nodes"),
        other => panic!("expected max_schema_nodes, got {other:?}"),
    }
}

#[test]
fn options_have_documented_defaults() {
    let o = SchemaOptions::default();
    assert_eq!(o.whitespace, Whitespace::Compact);
    assert_eq!(
        (o.max_recursion_depth, o.any_value_depth, o.max_regex_bytes),
        (3, 2, 1 << 20)
    );
    assert_eq!(
        (o.max_schema_nodes, o.forbid_unlisted_properties),
        (100_000, false)
    );
}

#[test]
fn unknown_keywords_and_unenforced_formats_are_annotations() {
    assert_language(
        json!({"type": "object", "properties": {"a": {"type": "integer", "x-kubernetes-int-or-string": true, "markdownDescription": "m"}}, "required": ["a"], "additionalProperties": false, "self": {"x": 1}}),
        &[r#"{"a":1}"#],
        &[r#"{"a":"1"}"#, "{}"],
    );
    assert_language(
        json!({"type": "string", "format": "hostname", "maxLength": 3}),
        &[r#""ab""#, r#""a b""#],
        &[r#""abcd""#, "1"],
    );
    // Enforced formats stay enforced.
    assert_language(
        json!({"type": "string", "format": "date"}),
        &[r#""2024-02-29""#],
        &[r#""2023-02-29""#, r#""x""#],
    );
}

#[test]
fn draft_04_to_07_spellings() {
    // Array `items` with `additionalItems`.
    assert_language(
        json!({"items": [{"type": "integer"}, {"type": "string"}], "additionalItems": false}),
        &["[]", "[1]", r#"[1,"a"]"#],
        &[r#"[1,"a",2]"#, r#"["a"]"#],
    );
    assert_language(
        json!({"items": [{"type": "integer"}], "additionalItems": {"type": "boolean"}}),
        &["[1,true,false]"],
        &["[1,2]"],
    );
    // Without an array `items`, `additionalItems` does nothing.
    assert_language(
        json!({"items": {"type": "integer"}, "additionalItems": false}),
        &["[1,2,3]"],
        &["[true]"],
    );
    // Boolean `exclusiveMinimum`/`exclusiveMaximum` modify `minimum`/`maximum`.
    assert_language(
        json!({"type": "integer", "minimum": 1, "exclusiveMinimum": true, "maximum": 5, "exclusiveMaximum": true}),
        &["2", "4"],
        &["1", "5"],
    );
    assert_language(
        json!({"type": "integer", "minimum": 1, "exclusiveMinimum": false}),
        &["1"],
        &["0"],
    );
    // Draft-04 `id` names a resource that `$ref`s resolve against, and `definitions`.
    assert_language(
        json!({
            "$schema": "http://json-schema.org/draft-04/schema#",
            "id": "http://x.org/root.json",
            "properties": {"a": {"$ref": "http://x.org/inner.json#/definitions/n"}},
            "required": ["a"],
            "additionalProperties": false,
            "definitions": {"inner": {"id": "inner.json", "definitions": {"n": {"type": "null"}}}}
        }),
        &[r#"{"a":null}"#],
        &[r#"{"a":1}"#],
    );
    // Up to draft-07, `$ref` hides its siblings; from 2019-09 on they apply beside it.
    let sibling = |dialect: &str| {
        json!({
            "$schema": dialect,
            "definitions": {"s": {"type": "string"}},
            "$ref": "#/definitions/s",
            "maxLength": 1
        })
    };
    assert_language(
        sibling("http://json-schema.org/draft-07/schema#"),
        &[r#""abc""#],
        &["1"],
    );
    assert_language(
        sibling("https://json-schema.org/draft/2020-12/schema"),
        &[r#""a""#],
        &[r#""abc""#],
    );
}

#[test]
fn registered_documents_resolve_remote_references() {
    let schema = json!({"type": "object", "properties": {"n": {"$ref": "https://example.com/defs.json#/$defs/small"}}, "required": ["n"], "additionalProperties": false});
    assert!(matches!(
        schema_to_regex(&schema, &SchemaOptions::default()),
        Err(Error::UnsupportedSchemaKeyword { keyword, .. }) if keyword == "$ref"
    ));
    let options = SchemaOptions::default().with_resource(
        "https://example.com/defs.json#",
        json!({"$defs": {"small": {"type": "integer", "minimum": 0, "maximum": 9}, "other": {"$ref": "#/$defs/small"}}}),
    );
    assert_eq!(options.resources().count(), 1);
    let check = checker_with(schema, &options);
    assert!(check(r#"{"n":7}"#));
    assert!(!check(r#"{"n":10}"#));
    // A registered document's own relative references resolve inside it.
    let chained = json!({"$ref": "https://example.com/defs.json#/$defs/other"});
    let check = checker_with(chained, &options);
    assert!(check("3") && !check("-1"));
}

/// Every object over keys `a`, `b`, `c` (listed, in order) then up to two extra keys from `x`, `y`, each
/// with value 1: the compiled regex must accept none the oracle rejects, and every valid one except those
/// the documented narrowing leaves out (a minimum reached only with two or more extra keys).
fn check_counts_against_the_oracle(schema: serde_json::Value, extras_allowed: bool) {
    let check = checker(schema.clone());
    let oracle = jsonschema::validator_for(&schema).unwrap();
    let mut accepted = 0;
    for listed in 0..8u32 {
        for extras in [&[][..], &["x"][..], &["x", "y"][..]] {
            let mut keys: Vec<&str> = ["a", "b", "c"]
                .iter()
                .enumerate()
                .filter(|(i, _)| listed & (1 << i) != 0)
                .map(|(_, k)| *k)
                .collect();
            keys.extend_from_slice(extras);
            let text = format!(
                "{{{}}}",
                keys.iter()
                    .map(|k| format!("\"{k}\":1"))
                    .collect::<Vec<_>>()
                    .join(",")
            );
            let valid = oracle.is_valid(&serde_json::from_str(&text).unwrap());
            let ours = check(&text);
            assert!(!ours || valid, "{schema} accepts the invalid {text}");
            let min = schema["minProperties"].as_u64().unwrap_or(0) as usize;
            let listed_count = keys.len() - extras.len();
            let narrowed = extras.len() >= 2 && listed_count + 1 < min;
            if valid && (extras.is_empty() || extras_allowed) && !narrowed {
                assert!(ours, "{schema} rejects the valid {text}");
            }
            accepted += usize::from(ours);
        }
    }
    assert!(accepted > 0 || !extras_allowed, "{schema} accepts nothing");
}

#[test]
fn min_and_max_properties_count_members() {
    let props = json!({"a": {"const": 1}, "b": {"const": 1}, "c": {"const": 1}});
    for (min, max) in [
        (0, None),
        (1, None),
        (2, None),
        (3, None),
        (4, None),
        (0, Some(0)),
        (0, Some(1)),
        (1, Some(2)),
        (2, Some(2)),
        (3, Some(4)),
        (5, Some(5)),
    ] {
        for additional in [json!(true), json!(false)] {
            for required in [json!([]), json!(["b"]), json!(["a", "c"])] {
                let mut schema = json!({
                    "type": "object", "properties": props, "required": required,
                    "additionalProperties": additional, "minProperties": min,
                });
                if let Some(max) = max {
                    schema["maxProperties"] = json!(max);
                }
                match schema_to_regex(&schema, &SchemaOptions::default()) {
                    Ok(_) => check_counts_against_the_oracle(schema, additional == json!(true)),
                    // Only a count no object can reach has no regex.
                    Err(Error::InvalidSchema { .. }) => assert!(
                        (additional == json!(false) && min > 3)
                            || max.is_some_and(|m| m < required.as_array().unwrap().len()),
                        "{schema}"
                    ),
                    // Reaching the minimum needs two extra keys, which may repeat each other.
                    Err(Error::UnsupportedSchemaKeyword { keyword, pointer }) => assert!(
                        keyword == "minProperties" && pointer.is_empty() && min > 4,
                        "{schema}"
                    ),
                    Err(other) => panic!("{schema}: {other:?}"),
                }
            }
        }
    }
    // Two extra keys may repeat each other: they never count twice towards a minimum.
    let check = checker(json!({"type": "object", "properties": {"a": true}, "minProperties": 2}));
    assert!(!check(r#"{"x":1,"x":2}"#) && check(r#"{"a":1,"x":2}"#));
    assert!(matches!(
        error_of(json!({"type": "object", "properties": {"a": true}, "minProperties": 3})),
        Error::UnsupportedSchemaKeyword { keyword, .. } if keyword == "minProperties"
    ));
    // A map with at least one entry, and one with at most one.
    assert_language(
        json!({"type": "object", "minProperties": 1}),
        &[r#"{"k":1}"#, r#"{"k":1,"l":[]}"#],
        &["{}"],
    );
    assert_language(
        json!({"type": "object", "maxProperties": 1}),
        &["{}", r#"{"k":1}"#],
        &[r#"{"k":1,"l":2}"#],
    );
}

#[test]
fn enums_are_deduplicated_and_factored() {
    // Duplicates by JSON equality (1 and 1.0, objects in any key order) leave one alternative each.
    let re = schema_to_regex(
        &json!({"enum": [1, 1.0, {"a": 1, "b": 2}, {"b": 2, "a": 1}, "ab", "ac", "ab"]}),
        &SchemaOptions::default(),
    )
    .unwrap();
    assert_eq!(re.matches("b").count(), 2, "{re}");
    assert_language(
        json!({"enum": ["ab", "ac", "a", 10, 1, null, [1, "x"]]}),
        &[
            r#""ab""#,
            r#""ac""#,
            r#""a""#,
            "10",
            "1",
            "null",
            r#"[1,"x"]"#,
        ],
        &[r#""ad""#, r#""""#, "100", "0", r#"[1,"y"]"#],
    );
    // 100,000 strings: linear to compile and far under the regex limit (a flat alternation was not).
    let values: Vec<String> = (0..100_000).map(|i| format!("value-{i}")).collect();
    let re = schema_to_regex(&json!({ "enum": values }), &SchemaOptions::default()).unwrap();
    assert!(re.len() < 600_000, "{}", re.len());
    // With whitespace allowed inside containers, they keep their own alternatives.
    let options =
        SchemaOptions::default().with_whitespace(crate::decoding::Whitespace::Bounded { max: 1 });
    let check = checker_with(json!({"enum": [[1, 2], "x", "y"]}), &options);
    assert!(check("[ 1, 2]") && check(r#""x""#) && !check(r#""z""#));
}

#[test]
fn multiple_of_is_exact_where_the_digits_decide_or_the_range_is_small() {
    let mut texts: Vec<String> = (-130..=130).map(|i| i.to_string()).collect();
    for t in [
        "0.07",
        "0.1",
        "1.5",
        "1.50",
        "2.25",
        "-0.3",
        "0.333",
        "1e2",
        "4.0",
        "12345678912345",
        "1000000",
        "-1000000",
        "1.000001",
        "99.99",
        "100.01",
    ] {
        texts.push(t.to_string());
    }
    let accepted = |schema: serde_json::Value| -> Vec<String> {
        let check = checker(schema.clone());
        let oracle = jsonschema::validator_for(&schema).unwrap();
        let mut out = Vec::new();
        for t in &texts {
            let valid = oracle.is_valid(&serde_json::from_str(t).unwrap());
            if check(t) {
                assert!(valid, "{schema} accepts the invalid {t}");
                out.push(t.clone());
            }
        }
        out
    };
    let has = |list: &[String], t: &str| list.iter().any(|x| x == t);
    // Unbounded: the last digits decide.
    for m in [2, 4, 5, 8, 10, 16, 20, 25, 40, 50, 100, 125, 1000] {
        let got = accepted(json!({"type": "integer", "multipleOf": m}));
        for i in -130..=130i64 {
            assert_eq!(has(&got, &i.to_string()), i % m == 0, "multipleOf {m}: {i}");
        }
        assert!(has(&got, "1000000") && has(&got, "-1000000"), "{m}");
    }
    // Non-negative, then a small bounded range of any divisor.
    let got = accepted(json!({"type": "integer", "multipleOf": 4, "minimum": 0}));
    assert!(has(&got, "0") && has(&got, "8") && !has(&got, "-8"));
    let got = accepted(json!({"type": "integer", "multipleOf": 4, "exclusiveMinimum": 0}));
    assert!(!has(&got, "0") && has(&got, "4"));
    let got = accepted(json!({"type": "integer", "multipleOf": 7, "minimum": -20, "maximum": 100}));
    for i in -130..=130i64 {
        assert_eq!(
            has(&got, &i.to_string()),
            (-20..=100).contains(&i) && i % 7 == 0,
            "{i}"
        );
    }
    let got = accepted(json!({"type": "number", "multipleOf": 3, "maximum": 9, "minimum": 9}));
    assert_eq!(got, vec!["9".to_string()]);
    assert_eq!(
        accepted(json!({"type": "integer", "multipleOf": 1})).len(),
        261 + 3
    );
    // Decimal divisors 10^-k.
    let got = accepted(json!({"type": "number", "multipleOf": 0.01}));
    for t in ["0.07", "1.5", "1.50", "2.25", "-0.3", "99.99", "7"] {
        assert!(has(&got, t), "0.01: {t}");
    }
    assert!(!has(&got, "0.333") && !has(&got, "1.000001"));
    let got = accepted(json!({"type": "number", "multipleOf": 0.1, "minimum": 0, "maximum": 100}));
    assert!(has(&got, "1.5") && has(&got, "100") && !has(&got, "-0.3") && !has(&got, "2.25"));
    // Every integer is a multiple of 0.5.
    assert!(accepted(json!({"type": "integer", "multipleOf": 0.5})).len() > 261);
    // What cannot be decided from the digits is refused.
    for schema in [
        json!({"type": "integer", "multipleOf": 3}),
        json!({"type": "integer", "multipleOf": 3, "minimum": 0}),
        json!({"type": "integer", "multipleOf": 4, "maximum": 0}),
        json!({"type": "integer", "multipleOf": 32}),
        json!({"type": "number", "multipleOf": 0.25}),
        json!({"type": "number", "multipleOf": 0.0000001}),
        json!({"allOf": [{"multipleOf": 2}, {"multipleOf": 5}], "type": "integer"}),
    ] {
        assert!(
            matches!(error_of(schema.clone()), Error::UnsupportedSchemaKeyword { keyword, .. } if keyword == "multipleOf"),
            "{schema}"
        );
    }
    invalid_at(json!({"multipleOf": 0}), "/multipleOf");
    invalid_at(json!({"multipleOf": "2"}), "/multipleOf");
}

#[test]
fn unique_items_over_small_domains_are_exact() {
    // Every array of up to 4 elements drawn from `a`, `b`, `c`, `d` (d outside the domain).
    let mut arrays: Vec<String> = vec!["[]".to_string()];
    let mut frontier: Vec<Vec<&str>> = vec![vec![]];
    for _ in 0..4 {
        let mut next = Vec::new();
        for prefix in &frontier {
            for e in ["\"a\"", "\"b\"", "\"c\"", "\"d\""] {
                let mut longer = prefix.clone();
                longer.push(e);
                arrays.push(format!("[{}]", longer.join(",")));
                next.push(longer);
            }
        }
        frontier = next;
    }
    for schema in [
        json!({"type": "array", "items": {"enum": ["a", "b", "c"]}, "uniqueItems": true}),
        json!({"type": "array", "items": {"enum": ["a", "b", "c", "a"]}, "uniqueItems": true, "minItems": 2}),
        json!({"type": "array", "items": {"enum": ["a", "b", "c", "d"], "not_a_keyword": 1}, "uniqueItems": true, "maxItems": 2}),
        json!({"type": "array", "items": {"type": "string", "enum": ["a", "b", 1]}, "uniqueItems": true}),
        // Six values (1,957 sequences) and eight with `maxItems: 3` (401) are within the sequence limit.
        json!({"type": "array", "items": {"enum": ["a", "b", "c", "e", "f", "g"]}, "uniqueItems": true}),
        json!({"type": "array", "items": {"enum": ["a", "b", "c", "e", "f", "g", "h", "i"]}, "uniqueItems": true, "maxItems": 3}),
    ] {
        let check = checker(schema.clone());
        let oracle = jsonschema::validator_for(&schema).unwrap();
        for text in &arrays {
            let valid = oracle.is_valid(&serde_json::from_str(text).unwrap());
            assert_eq!(check(text), valid, "{schema}: {text}");
        }
    }
    assert_language(
        json!({"type": "array", "items": {"type": "boolean"}, "uniqueItems": true}),
        &["[]", "[true]", "[false,true]", "[true,false]"],
        &["[true,true]", "[true,false,true]", "[null]"],
    );
    // At most one element is always unique.
    assert_language(
        json!({"type": "array", "uniqueItems": true, "maxItems": 1}),
        &["[]", r#"[{"a":1}]"#],
        &["[1,2]"],
    );
    // An open or large domain cannot be checked by a regular language.
    for schema in [
        json!({"type": "array", "items": {"type": "string"}, "uniqueItems": true}),
        json!({"type": "array", "uniqueItems": true}),
        json!({"type": "array", "items": {"enum": [1, 2, 3, 4, 5, 6, 7]}, "uniqueItems": true}),
        json!({"type": "array", "items": {"enum": (0..33).collect::<Vec<_>>()}, "uniqueItems": true, "maxItems": 2}),
        json!({"type": "array", "prefixItems": [{"const": 1}], "items": {"const": 2}, "uniqueItems": true}),
    ] {
        unsupported_at(schema, "uniqueItems", "");
    }
    invalid_at(json!({"uniqueItems": 1}), "/uniqueItems");
}

/// Every object of up to two distinct keys from a small set (ASCII and not, matching the patterns or not)
/// with values from a small set, checked against the `jsonschema` oracle: never an invalid one accepted,
/// and each of `must_accept` accepted.
fn check_pattern_properties(schema: serde_json::Value, must_accept: &[&str]) {
    let check = checker(schema.clone());
    let oracle = jsonschema::validator_for(&schema).unwrap();
    let keys = ["a", "b", "xa", "x-", "x-1", "é", "xé"];
    let values = ["1", "-2", r#""s""#, "null"];
    let mut texts: Vec<String> = vec!["{}".into()];
    for k1 in keys {
        for v1 in values {
            texts.push(format!("{{\"{k1}\":{v1}}}"));
            for k2 in keys.iter().filter(|k| **k != k1) {
                for v2 in values {
                    texts.push(format!("{{\"{k1}\":{v1},\"{k2}\":{v2}}}"));
                }
            }
        }
    }
    let mut accepted = 0;
    for text in &texts {
        let ours = check(text);
        let valid = oracle.is_valid(&serde_json::from_str(text).unwrap());
        assert!(!ours || valid, "{schema} accepts the invalid {text}");
        accepted += usize::from(ours);
    }
    for text in must_accept {
        assert!(
            oracle.is_valid(&serde_json::from_str(text).unwrap()),
            "{text}"
        );
        assert!(check(text), "{schema} rejects the valid {text}");
    }
    assert!(accepted >= must_accept.len(), "{schema}");
}

#[test]
fn pattern_properties_never_accept_an_invalid_object() {
    // Only pattern keys: each value must satisfy its pattern's schema.
    check_pattern_properties(
        json!({"type": "object", "patternProperties": {"^x-": {"type": "integer"}}, "additionalProperties": false}),
        &["{}", r#"{"x-":1}"#, r#"{"x-":1,"x-1":-2}"#],
    );
    // Listed properties first; keys matching the pattern (but no listed name) take its schema, other
    // extra keys both schemas.
    check_pattern_properties(
        json!({"type": "object", "properties": {"a": {"type": "integer"}}, "patternProperties": {"^x": {"type": "string"}}}),
        &[
            r#"{"a":1}"#,
            r#"{"a":1,"xa":"s"}"#,
            r#"{"x-":"s","xé":"s"}"#,
        ],
    );
    // A listed name matching the pattern must satisfy both; additional keys the extra schema and the
    // pattern's.
    check_pattern_properties(
        json!({
            "properties": {"xa": {"type": ["string", "integer"]}},
            "patternProperties": {"^x": {"type": "string"}},
            "additionalProperties": {"type": ["null", "string"]}
        }),
        &[r#"{"xa":"s"}"#, r#"{"xa":"s","b":"s"}"#],
    );
    // Two patterns: extra keys satisfy both schemas.
    check_pattern_properties(
        json!({"patternProperties": {"^x": {"type": "integer"}, "a$": {"minimum": 0}}, "additionalProperties": false}),
        &[r#"{"xa":1}"#, r#"{"x-":1}"#],
    );
    // A required name that matches a pattern takes the pattern's schema, not `additionalProperties`.
    check_pattern_properties(
        json!({"required": ["x-1"], "patternProperties": {"^x-": {"type": "integer"}}, "additionalProperties": false}),
        &[r#"{"x-1":1}"#],
    );
    // A listed name that is not plain ASCII is taken to match every pattern.
    check_pattern_properties(
        json!({"properties": {"é": {}}, "patternProperties": {"\\w": {"type": "integer"}}, "additionalProperties": {"type": "null"}}),
        &[r#"{"é":1}"#],
    );
    // `\s` reads U+FEFF as a space in ECMA-262 but not in Unicode: a name holding it must satisfy the
    // pattern's schema too, whichever reading the validator takes.
    let schema =
        json!({"properties": {"a\u{feff}": {}}, "patternProperties": {"\\s": {"type": "integer"}}});
    let check = checker(schema.clone());
    assert!(check("{\"a\u{feff}\":1}"));
    assert!(!check("{\"a\u{feff}\":\"s\"}"), "{schema}");
}

#[test]
fn pattern_properties_merged_with_other_object_keywords_are_refused() {
    unsupported_at(
        json!({"allOf": [{"patternProperties": {"^x": {}}}, {"properties": {"a": {}}}]}),
        "patternProperties",
        "/allOf/0/patternProperties",
    );
    unsupported_at(
        json!({"patternProperties": {"(?=x)": {}}}),
        "patternProperties",
        "/patternProperties/(?=x)",
    );
}

#[test]
fn decidable_not_is_exact_against_the_oracle() {
    let values = [
        "null",
        "true",
        "1",
        "-3",
        "1.5",
        r#""s""#,
        "[]",
        "[1]",
        "{}",
        r#"{"a":1}"#,
        r#"{"b":1}"#,
        r#"{"a":1,"b":2}"#,
    ];
    for not in [
        json!(true),
        json!(false),
        json!({}),
        json!({"description": "annotations only"}),
        json!({"type": "string"}),
        json!({"type": ["integer", "null"]}),
        json!({"type": "number"}),
        json!({"required": ["a"]}),
        json!({"required": []}),
        json!({"anyOf": [{"required": ["a"]}, {"required": ["b"]}]}),
        json!({"anyOf": [{"type": "object"}, {"type": "array"}]}),
        json!({"minimum": 3}),
        json!({"exclusiveMaximum": 1}),
        json!({"required": ["a", "b"]}),
        json!({"type": "string", "maxLength": 2}),
        json!({"minLength": 2}),
        json!({"anyOf": [{"required": ["a"]}, {"minimum": 1}]}),
        json!({"const": 1}),
        json!({"const": "s"}),
        json!({"enum": [null, true, 1.5, "s"]}),
        json!({"type": "integer", "enum": [1, 2, "s"]}),
        json!({"not": {"const": 1}}),
        json!({"properties": {"a": {"const": 1}}}),
        json!({"properties": {"a": {"type": "integer"}}, "required": ["a"]}),
        json!({"properties": {"b": {"minimum": 2}, "a": true}}),
        json!({"oneOf": [{"const": 1}, {"type": "string"}]}),
    ] {
        for schema in [
            json!({"not": not}),
            json!({"type": "object", "properties": {"a": {"type": "integer"}, "b": {}}, "not": not}),
        ] {
            let oracle = jsonschema::validator_for(&schema).unwrap();
            let check = match super::schema_to_regex(&schema, &SchemaOptions::default()) {
                Ok(_) => checker(schema.clone()),
                // No value at all: nothing may be valid.
                Err(Error::InvalidSchema { .. }) => {
                    for text in values {
                        let value = serde_json::from_str(text).unwrap();
                        assert!(!oracle.is_valid(&value), "{schema} refused, {text} valid");
                    }
                    continue;
                }
                Err(e) => panic!("{schema}: {e:?}"),
            };
            for text in values {
                let valid = oracle.is_valid(&serde_json::from_str(text).unwrap());
                // The one narrowing: `not` an integer type leaves numbers out.
                let narrowed = text == "1.5"
                    && not.as_object().is_some_and(|m| m.len() == 1)
                    && not["type"].to_string().contains("integer");
                if narrowed {
                    assert!(!check(text), "{schema} on {text}");
                } else {
                    assert_eq!(check(text), valid, "{schema} on {text}");
                }
            }
        }
    }
    for undecidable in [
        json!({"pattern": "a"}),
        json!({"multipleOf": 2}),
        json!({"items": {"type": "integer"}}),
        json!({"minItems": 1}),
        json!({"additionalProperties": false}),
        json!({"minProperties": 1}),
        json!({"anyOf": [{"required": ["a"]}, {"pattern": "a"}]}),
        json!({"not": {"type": "integer"}}),
    ] {
        unsupported_at(json!({"not": undecidable}), "not", "");
    }
    // A property's complement is decided when compiled: refused at the property.
    unsupported_at(
        json!({"not": {"properties": {"a": {"pattern": "x"}}}}),
        "not",
        "/not/properties/a",
    );
    // Excluded values of a type with other keywords of that type cannot be subtracted.
    unsupported_at(
        json!({"type": "string", "minLength": 1, "not": {"const": "s"}}),
        "not",
        "/not",
    );
    // The same refusals where the complement is an `if`'s (the values that fail it) name `if`.
    unsupported_at(
        json!({"if": {"properties": {"a": {"pattern": "x"}}}, "then": {"required": ["a"]}}),
        "if",
        "/if/properties/a",
    );
    unsupported_at(
        json!({"type": "string", "minLength": 1, "if": {"const": "s"}, "then": {"maxLength": 3}}),
        "if",
        "/if",
    );
    // A `not` inside an `if` is still the `not`'s own refusal.
    unsupported_at(
        json!({"if": {"not": {"pattern": "a"}}, "then": {"minLength": 1}}),
        "not",
        "/if",
    );
}

#[test]
fn contains_is_exact_against_the_oracle() {
    let elements = ["1", "2", r#""s""#, "null"];
    let mut texts = vec!["[]".to_string()];
    for a in elements {
        texts.push(format!("[{a}]"));
        for b in elements {
            texts.push(format!("[{a},{b}]"));
            for c in elements {
                texts.push(format!("[{a},{b},{c}]"));
            }
        }
    }
    for schema in [
        json!({"type": "array", "contains": {"type": "string"}}),
        json!({"type": "array", "items": {"type": ["integer", "string"]}, "contains": {"const": 1}}),
        json!({"type": "array", "contains": {"type": "integer"}, "minContains": 2}),
        json!({"type": "array", "contains": {"type": "integer"}, "minContains": 2, "minItems": 2}),
        json!({"type": "array", "contains": {"type": "null"}, "minContains": 0}),
        json!({"contains": {"const": 2}}),
        json!({"type": "array", "items": {"type": "string"}, "contains": {"type": "integer"}}),
    ] {
        let oracle = jsonschema::validator_for(&schema).unwrap();
        let check = match super::schema_to_regex(&schema, &SchemaOptions::default()) {
            Ok(_) => checker(schema.clone()),
            Err(Error::InvalidSchema { .. }) => {
                for text in &texts {
                    assert!(!oracle.is_valid(&serde_json::from_str(text).unwrap()));
                }
                continue;
            }
            Err(e) => panic!("{schema}: {e:?}"),
        };
        for text in &texts {
            let valid = oracle.is_valid(&serde_json::from_str(text).unwrap());
            assert_eq!(check(text), valid, "{schema} on {text}");
        }
    }
    for (schema, keyword) in [
        (json!({"contains": {}, "maxContains": 2}), "maxContains"),
        (json!({"contains": {}, "minContains": 9}), "minContains"),
        (json!({"contains": {}, "maxItems": 3}), "contains"),
        (json!({"contains": {}, "prefixItems": [{}]}), "contains"),
        (
            json!({"allOf": [{"contains": {"const": 1}}, {"contains": {"const": 2}}]}),
            "contains",
        ),
    ] {
        let err = super::schema_to_regex(&schema, &SchemaOptions::default()).unwrap_err();
        assert!(
            matches!(&err, Error::UnsupportedSchemaKeyword { keyword: k, .. } if k == keyword),
            "{schema}: {err:?}"
        );
    }
}

#[test]
fn any_key_order_accepts_every_order_and_nothing_invalid() {
    let keys = [("a", "1"), ("b", r#""s""#), ("c", "null"), ("x", "1")];
    let mut texts: Vec<String> = vec!["{}".into()];
    // Every ordered selection of distinct keys.
    fn grow(prefix: Vec<usize>, n: usize, out: &mut Vec<Vec<usize>>) {
        for k in 0..n {
            if !prefix.contains(&k) {
                let mut next = prefix.clone();
                next.push(k);
                out.push(next.clone());
                grow(next, n, out);
            }
        }
    }
    let mut orders = Vec::new();
    grow(Vec::new(), keys.len(), &mut orders);
    for order in orders {
        let members: Vec<String> = order
            .iter()
            .map(|&k| format!("\"{}\":{}", keys[k].0, keys[k].1))
            .collect();
        texts.push(format!("{{{}}}", members.join(",")));
    }
    let props = json!({"a": {"type": "integer"}, "b": {"type": "string"}, "c": {"type": "null"}});
    for (schema, extras_last) in [
        (
            json!({"type": "object", "properties": props, "required": ["a"], "additionalProperties": false}),
            false,
        ),
        (
            json!({"type": "object", "properties": props, "required": ["b", "c"]}),
            true,
        ),
        (json!({"type": "object", "properties": props}), true),
    ] {
        let options = SchemaOptions::default().with_any_key_order(6);
        let check = checker_with(schema.clone(), &options);
        let oracle = jsonschema::validator_for(&schema).unwrap();
        for text in &texts {
            let valid = oracle.is_valid(&serde_json::from_str(text).unwrap());
            let ours = check(text);
            assert!(!ours || valid, "{schema} accepts the invalid {text}");
            // The narrowing left: extra keys come after the listed ones.
            let extra_inside = extras_last
                && text.find("\"x\"").is_some_and(|at| {
                    ["\"a\"", "\"b\"", "\"c\""]
                        .iter()
                        .any(|k| text[at..].contains(k))
                });
            if valid && !extra_inside {
                assert!(ours, "{schema} rejects the valid {text}");
            }
        }
    }
    // Off by default: schema order only.
    let schema = json!({"type": "object", "properties": props, "additionalProperties": false});
    assert!(!checker(schema.clone())(r#"{"b":"s","a":1}"#));
    let options = SchemaOptions::default().with_any_key_order(2);
    // More members than the option allows: schema order.
    assert!(!checker_with(schema, &options)(r#"{"b":"s","a":1}"#));
}

/// `oneOf` whose branches include `not` (of every decidable kind) and simple schemas: whatever compiles
/// never accepts a value the `jsonschema` oracle rejects. The disjointness proof must use what a branch
/// allows, not the narrower regex of `not {type: integer}` (which leaves numbers with a fraction out).
#[test]
fn one_of_with_not_branches_is_sound_against_the_oracle() {
    let values = [
        "null",
        "true",
        "1",
        "-3",
        "1.5",
        r#""s""#,
        "[]",
        "{}",
        r#"{"a":1}"#,
        r#"{"a":1.5}"#,
    ];
    let nots = [
        json!({"type": "integer"}),
        json!({"type": ["integer", "null"]}),
        json!({"type": "number"}),
        json!({"type": "string"}),
        json!({"type": ["null", "boolean", "object", "array", "string", "integer"]}),
        json!({"required": ["a"]}),
        json!({"anyOf": [{"type": "integer"}, {"type": "string"}]}),
    ];
    let mut others: Vec<serde_json::Value> = vec![
        json!({"type": "number"}),
        json!({"type": "integer"}),
        json!({"type": "string"}),
        json!({"const": 1.5}),
        json!({"enum": [1.5, "s"]}),
        json!({"type": "object", "required": ["a"]}),
        json!({"type": "object", "properties": {"a": {}}, "additionalProperties": {"not": {"type": "integer"}}}),
    ];
    others.extend(nots.iter().map(|n| json!({"not": n})));
    let mut compiled = 0;
    for not in &nots {
        for other in &others {
            for schema in [
                json!({"oneOf": [{"not": not}, other]}),
                json!({"oneOf": [other, {"not": not}]}),
                json!({"type": "object", "properties": {"a": {"oneOf": [{"not": not}, other]}}}),
            ] {
                let oracle = jsonschema::validator_for(&schema).unwrap();
                match super::schema_to_regex(&schema, &SchemaOptions::default()) {
                    Ok(_) => compiled += 1,
                    Err(Error::UnsupportedSchemaKeyword { .. } | Error::InvalidSchema { .. }) => {
                        continue;
                    }
                    Err(e) => panic!("{schema}: {e:?}"),
                }
                let check = checker(schema.clone());
                for text in values {
                    let valid = oracle.is_valid(&serde_json::from_str(text).unwrap());
                    assert!(!check(text) || valid, "{schema} accepts the invalid {text}");
                }
            }
        }
    }
    // The disjoint pairs (`not integer` and `integer`, `not string` and `string`, ...) still compile.
    assert!(compiled >= 10, "only {compiled} schemas compiled");
}

#[test]
fn one_of_not_integer_and_number_is_refused() {
    // Regression: `1.5` matches both branches, so the schema rejects it; proving the branches disjoint
    // from the narrowed `not integer` (no numbers) compiled it as `anyOf`, which accepted `1.5`.
    unsupported_at(
        json!({"oneOf": [{"not": {"type": "integer"}}, {"type": "number"}]}),
        "oneOf",
        "",
    );
    // Exactly complementary branches are still disjoint.
    assert_language(
        json!({"oneOf": [{"not": {"type": "integer"}}, {"type": "integer"}]}),
        &["1", "null", r#""s""#],
        &[],
    );
}

#[test]
fn any_key_order_over_its_member_limit_is_a_typed_error() {
    for (count, n) in [
        (64usize, 64usize),
        (64, usize::MAX),
        (65, 65),
        (30, 1000),
        (30, 30),
    ] {
        let props: serde_json::Map<String, serde_json::Value> = (0..count)
            .map(|i| (format!("p{i}"), json!({"type": "integer"})))
            .collect();
        let names: Vec<String> = props.keys().cloned().collect();
        let schema = json!({"type": "object", "properties": props, "required": names});
        let options = SchemaOptions::default().with_any_key_order(n);
        match super::schema_to_regex(&schema, &options) {
            Err(Error::LimitExceeded { limit, detail }) => {
                assert_eq!(limit, "any_key_order", "{count} members: {detail}");
                assert!(detail.contains(&count.to_string()), "{detail}");
                assert!(
                    detail.contains(&ANY_KEY_ORDER_MAX_MEMBERS.to_string()),
                    "{detail}"
                );
            }
            other => panic!("{count} members, any_key_order {n}: {other:?}"),
        }
    }
    // Below the cap the option still works, and an option above the cap is fine for small objects.
    let schema =
        json!({"type": "object", "properties": {"a": {}, "b": {}}, "required": ["a", "b"]});
    let options = SchemaOptions::default().with_any_key_order(usize::MAX);
    let check = checker_with(schema, &options);
    assert!(check(r#"{"b":1,"a":2}"#) && check(r#"{"a":1,"b":2}"#) && !check("{}"));
}

/// Values for the `if`/`then`/`else` and complement checks: scalars, and objects over a discriminator
/// `kind` with members `x` and `y`.
const CONDITION_VALUES: &[&str] = &[
    "null",
    "true",
    "0",
    "1",
    "2",
    "1.5",
    r#""a""#,
    r#""abc""#,
    "[]",
    "[1]",
    "{}",
    r#"{"kind":"a"}"#,
    r#"{"kind":"b"}"#,
    r#"{"kind":"c"}"#,
    r#"{"kind":1}"#,
    r#"{"kind":"a","x":1}"#,
    r#"{"kind":"b","x":1}"#,
    r#"{"kind":"a","x":"s"}"#,
    r#"{"kind":"b","y":true}"#,
    r#"{"kind":"a","y":true}"#,
    r#"{"kind":"a","x":1,"y":true}"#,
    r#"{"kind":"c","x":0,"y":false}"#,
    r#"{"x":1}"#,
    r#"{"x":0}"#,
    r#"{"y":true}"#,
    r#"{"x":1,"y":true}"#,
];

/// Checks that `schema` compiles (with keys in any order, so that member order is no narrowing here)
/// and accepts exactly what the `jsonschema` oracle calls valid among [`CONDITION_VALUES`]; a schema with
/// no valid value may be refused as such. Returns whether it compiled.
fn assert_exact_on_condition_values(schema: &serde_json::Value) -> bool {
    let oracle = jsonschema::validator_for(schema).unwrap();
    // Untyped members nest one level: enough for these values, and small enough in any order.
    let options = SchemaOptions::default()
        .with_any_key_order(4)
        .with_any_value_depth(1);
    match super::schema_to_regex(schema, &options) {
        Ok(_) => {}
        Err(Error::InvalidSchema { .. }) => {
            for text in CONDITION_VALUES {
                let value = serde_json::from_str(text).unwrap();
                assert!(!oracle.is_valid(&value), "{schema} refused, {text} valid");
            }
            return false;
        }
        Err(e) => panic!("{schema}: {e:?}"),
    }
    let check = checker_with(schema.clone(), &options);
    for text in CONDITION_VALUES {
        let valid = oracle.is_valid(&serde_json::from_str(text).unwrap());
        assert_eq!(check(text), valid, "{schema} on {text}");
    }
    true
}

#[test]
fn if_then_else_is_exact_against_the_oracle() {
    let conditions = [
        json!({"properties": {"kind": {"const": "a"}}}),
        json!({"properties": {"kind": {"const": "a"}}, "required": ["kind"]}),
        json!({"properties": {"kind": {"enum": ["a", "b"]}}}),
        json!({"properties": {"kind": {"not": {"const": "a"}}}}),
        json!({"properties": {"kind": {"type": "string"}}, "required": ["kind"]}),
        json!({"properties": {"x": {"minimum": 1}}}),
        json!({"required": ["x"]}),
        json!({"type": "object"}),
        json!({"type": "string", "maxLength": 1}),
        json!({"const": 1}),
        json!({"not": {"properties": {"kind": {"const": "b"}}}}),
        json!({"anyOf": [{"properties": {"kind": {"const": "a"}}, "required": ["kind"]}, {"required": ["y"]}]}),
        json!(true),
        json!(false),
    ];
    let consequences = [
        json!({"required": ["x"]}),
        json!({"properties": {"x": {"type": "integer", "minimum": 1}}}),
        json!({"properties": {"y": {"const": true}}, "required": ["y"]}),
        json!({"type": "object", "properties": {"kind": {}, "x": {}}, "additionalProperties": false}),
        json!(false),
    ];
    let mut compiled = 0;
    for condition in &conditions {
        for then in &consequences {
            for otherwise in &consequences {
                // The members listed (with no constraint) so that key order is no narrowing.
                let listed = json!({"kind": {}, "x": {}, "y": {}});
                let mut schemas = vec![
                    json!({"properties": listed, "if": condition, "then": then, "else": otherwise}),
                    json!({
                        "type": "object",
                        "properties": {"kind": {"enum": ["a", "b", "c", 1]}, "x": {}, "y": {}},
                        "if": condition, "then": then, "else": otherwise
                    }),
                ];
                if then == otherwise {
                    schemas.push(json!({"properties": listed, "if": condition, "then": then}));
                    schemas.push(json!({"properties": listed, "if": condition, "else": otherwise}));
                }
                for schema in schemas {
                    compiled += usize::from(assert_exact_on_condition_values(&schema));
                }
            }
        }
    }
    assert!(compiled > 500, "only {compiled} compiled");
}

#[test]
fn if_then_over_one_discriminator_is_exact_and_pruned() {
    // One `if`/`then` per value of a discriminator: cases that contradict each other are cut when
    // compiled, so the regex grows with the number of cases, not with their subsets.
    let cases: Vec<serde_json::Value> = ["a", "b", "c"]
        .iter()
        .zip([json!({"required": ["x"]}), json!({"required": ["y"]}), json!({"properties": {"x": {"const": 0}}})])
        .map(|(kind, then)| {
            json!({"if": {"properties": {"kind": {"const": kind}}, "required": ["kind"]}, "then": then})
        })
        .collect();
    let schema = json!({
        "type": "object",
        "properties": {"kind": {"type": "string"}, "x": {"type": "integer"}, "y": {"type": "boolean"}},
        "required": ["kind"],
        "allOf": cases
    });
    assert!(assert_exact_on_condition_values(&schema));
    // Twelve cases compile well within the node budget.
    let many: Vec<serde_json::Value> = (0..12)
        .map(|i| {
            json!({"if": {"properties": {"kind": {"const": format!("k{i}")}}, "required": ["kind"]},
                   "then": {"properties": {"x": {"const": i}}, "required": ["x"]}})
        })
        .collect();
    let schema = json!({
        "type": "object",
        "properties": {"kind": {"type": "string"}, "x": {"type": "integer"}},
        "required": ["kind"],
        "additionalProperties": false,
        "allOf": many
    });
    let check = checker(schema.clone());
    assert!(check(r#"{"kind":"k3","x":3}"#) && check(r#"{"kind":"other","x":5}"#));
    assert!(!check(r#"{"kind":"k3","x":4}"#) && !check(r#"{"kind":"k3"}"#));
}

#[test]
fn excluded_values_are_exact_for_scalars() {
    assert_language(
        json!({"type": "integer", "not": {"enum": [0, 2, 10]}}),
        &["1", "-1", "3", "9", "11", "100"],
        &["0", "2", "10"],
    );
    assert_language(
        json!({"type": "number", "minimum": 0, "maximum": 3, "not": {"const": 1}}),
        &["0", "0.5", "1.5", "3"],
        &["1", "1.0", "-1", "3.5"],
    );
    assert_language(
        json!({"type": ["boolean", "null"], "not": {"enum": [true, null]}}),
        &["false"],
        &["true", "null"],
    );
    assert_language(
        json!({"type": "string", "not": {"enum": ["a", "ab"]}}),
        &[r#""""#, r#""b""#, r#""abc""#, r#""aa""#],
        &[r#""a""#, r#""ab""#, r#""\u0061""#],
    );
    // The narrowing: strings differing from the excluded ones are written without escapes.
    assert!(!checker(json!({"type": "string", "not": {"const": "a"}}))(
        r#""\n""#
    ));
    assert_language(
        json!({"enum": ["a", "b", 1, 2], "not": {"enum": ["b", 2]}}),
        &[r#""a""#, "1"],
        &[r#""b""#, "2"],
    );
    invalid_at(json!({"const": "a", "not": {"const": "a"}}), "");
}

/// `oneOf` proofs (types in common, constant or excluded discriminators, required keys another branch
/// forbids or does not allow, all within the rest of the schema object): every pair of branches under
/// each context either is refused or compiles exactly, checked against the `jsonschema` oracle.
#[test]
fn one_of_proofs_in_context_are_exact_against_the_oracle() {
    // The members listed (with no constraint) so that key order is no narrowing.
    let contexts = [
        json!({"properties": {"kind": {}, "x": {}, "y": {}}}),
        json!({"type": "object", "properties": {"kind": {}, "x": {}, "y": {}}}),
        json!({"type": ["object", "string"], "properties": {"kind": {}, "x": {}, "y": {}}}),
        json!({
            "type": "object",
            "properties": {"kind": {"enum": ["a", "b", "c", 1]}, "x": {}, "y": {}},
            "additionalProperties": false
        }),
    ];
    let branches = [
        json!({"properties": {"kind": {"const": "a"}}, "required": ["kind"]}),
        json!({"properties": {"kind": {"const": "b"}}, "required": ["kind"]}),
        json!({"properties": {"kind": {"not": {"const": "a"}}}, "required": ["kind"]}),
        json!({"properties": {"kind": {"enum": ["a", "b"]}}, "required": ["kind"]}),
        json!({"properties": {"kind": {"type": "integer"}}, "required": ["kind"]}),
        json!({"required": ["x"]}),
        json!({"properties": {"x": false}}),
        json!({"not": {"required": ["x"]}}),
        json!({"type": ["object", "string"], "properties": {"kind": {"const": "c"}}, "required": ["kind"]}),
        json!({"type": "object", "properties": {"kind": {}}, "additionalProperties": false}),
        json!({"type": "string"}),
        json!({"const": "a"}),
        json!({"not": {"const": "a"}}),
    ];
    let mut compiled = 0;
    for context in &contexts {
        for (i, a) in branches.iter().enumerate() {
            for b in &branches[i + 1..] {
                let mut schema = context.clone();
                schema["oneOf"] = json!([a, b]);
                let options = SchemaOptions::default()
                    .with_any_key_order(4)
                    .with_any_value_depth(1);
                match super::schema_to_regex(&schema, &options) {
                    Err(Error::UnsupportedSchemaKeyword { keyword, .. }) if keyword == "oneOf" => {}
                    _ => compiled += usize::from(assert_exact_on_condition_values(&schema)),
                }
            }
        }
    }
    assert!(compiled >= 60, "only {compiled} compiled");
    // Proofs that need the context: branches without `type` under an object schema.
    for schema in [
        json!({"type": "object", "properties": {"kind": {}, "x": {}, "y": {}}, "oneOf": [
            {"properties": {"kind": {"const": "a"}}, "required": ["kind"]},
            {"properties": {"kind": {"const": "b"}}, "required": ["kind"]}
        ]}),
        json!({"type": "object", "properties": {"kind": {}, "x": {}, "y": {}}, "oneOf": [{"required": ["x"]}, {"properties": {"x": false}}]}),
        json!({"type": "object", "properties": {"kind": {"enum": ["a", "b"]}, "x": {}, "y": {}}, "required": ["kind"], "oneOf": [
            {"properties": {"kind": {"const": "a"}}},
            {"properties": {"kind": {"const": "b"}}, "required": ["y"]}
        ]}),
    ] {
        assert!(assert_exact_on_condition_values(&schema), "{schema}");
    }
    // Without the context the same branches overlap (a string satisfies both).
    unsupported_at(
        json!({"oneOf": [{"required": ["x"]}, {"properties": {"x": false}}]}),
        "oneOf",
        "",
    );
}

/// `schema` with every `{"$ref": …}` object given a no-op `minLength: 0` beside it, which keeps it out of
/// the compiler's cache of `$ref`-only subschemas (and leaves its regex as it was).
fn uncached(schema: &serde_json::Value) -> serde_json::Value {
    match schema {
        serde_json::Value::Object(map) => {
            let mut out: serde_json::Map<String, serde_json::Value> =
                map.iter().map(|(k, v)| (k.clone(), uncached(v))).collect();
            if map.len() == 1 && map.contains_key("$ref") {
                out.insert("minLength".to_string(), json!(0));
            }
            serde_json::Value::Object(out)
        }
        serde_json::Value::Array(items) => {
            serde_json::Value::Array(items.iter().map(uncached).collect())
        }
        other => other.clone(),
    }
}

#[test]
fn a_ref_used_many_times_compiles_as_its_inlined_copies() {
    let point = json!({
        "type": "object",
        "properties": {"x": {"type": "integer", "minimum": 3}, "tag": {"type": "string", "maxLength": 4}},
        "required": ["x"]
    });
    let with_refs = json!({
        "type": "object",
        "properties": {
            "a": {"$ref": "#/$defs/point"},
            "b": {"$ref": "#/$defs/point", "description": "the same"},
            "c": {"type": "array", "items": {"$ref": "#/$defs/point"}},
            "d": {"type": "object", "additionalProperties": {"$ref": "#/$defs/point"}}
        },
        "$defs": {"point": point}
    });
    let inlined = json!({
        "type": "object",
        "properties": {
            "a": point,
            "b": point,
            "c": {"type": "array", "items": point},
            "d": {"type": "object", "additionalProperties": point}
        }
    });
    let options = SchemaOptions::default();
    let cached = schema_to_regex(&with_refs, &options).unwrap();
    assert_eq!(cached, schema_to_regex(&inlined, &options).unwrap());
    assert_eq!(
        cached,
        schema_to_regex(&uncached(&with_refs), &options).unwrap()
    );
}

#[test]
fn a_recursive_ref_used_many_times_compiles_and_counts_as_without_the_cache() {
    // A tree whose node is used from several places, at every recursion depth.
    let schema = json!({
        "$defs": {
            "node": {
                "anyOf": [
                    {"type": "string"},
                    {
                        "type": "object",
                        "properties": {"left": {"$ref": "#/$defs/node"}, "right": {"$ref": "#/$defs/node"}},
                        "additionalProperties": {"$ref": "#/$defs/node"}
                    },
                    {"type": "array", "items": {"$ref": "#/$defs/node"}}
                ]
            }
        },
        "type": "object",
        "properties": {"one": {"$ref": "#/$defs/node"}, "two": {"$ref": "#/$defs/node"}}
    });
    let plain = uncached(&schema);
    for depth in [1, 2, 3] {
        let options = SchemaOptions::default().with_max_recursion_depth(depth);
        let expected = schema_to_regex(&plain, &options).unwrap();
        assert_eq!(
            schema_to_regex(&schema, &options).unwrap(),
            expected,
            "depth {depth}"
        );
        // The least `max_schema_nodes` that compiles it is the same with the cache.
        let compiles = |s: &serde_json::Value, nodes: usize| {
            schema_to_regex(s, &options.clone().with_max_schema_nodes(nodes)).is_ok()
        };
        let mut least = 1;
        while !compiles(&plain, least) {
            least *= 2;
        }
        let (mut lo, mut hi) = (least / 2, least);
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            if compiles(&plain, mid) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        assert!(compiles(&schema, hi), "depth {depth}: {hi} nodes");
        assert!(
            !compiles(&schema, hi - 1),
            "depth {depth}: {} nodes",
            hi - 1
        );
    }
}
